"""Compile every numba kernel once, at set-up, so that nodes load them from numba's cache.

Every module of the plen packages that imports numba and defines a top-level ``warm_up()``
(the ETC step modules under `plen_locate.etc`, `plen_locate.refocus.kernels`, ...) is a
*kernel module*: its ``warm_up`` compiles, or loads from the cache, its kernels for the argument
types the locators use. ``cache=True`` keeps the compiled code next to each source file
(``__pycache__``, or under ``NUMBA_CACHE_DIR`` when that is set), so `warm_up_all` run by
``./plen setup`` writes exactly where a node started later reads.

numba checks a cached kernel only against its own source file: a kernel that calls a kernel
of another module (``frame_kernel`` -> ``detection._peak_centroids``, every step ->
``_shared_kernels``) keeps the callee's old code after only the callee's file changed. So the
set-up stamps the kernel modules' sources (with the numba and Python versions) and, when the
stamp differs, removes our packages' numba cache files before compiling again: a stale cache
is recompiled, never reused.

Run ``python -m plen_locate.kernel_cache --stamp FILE`` (``./plen setup`` does); it prints
one line per step to stderr.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.util
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

#: the packages whose modules may hold kernels
PACKAGES = ("plen_locate", "plen_track", "plen_driver")
#: the files numba's cache writes beside a source (index and compiled code)
CACHE_SUFFIXES = (".nbi", ".nbc")

_USES_NUMBA = re.compile(r"^(from numba[ .]|import numba)", re.MULTILINE)
_DEFINES_WARM_UP = re.compile(r"^def warm_up\(", re.MULTILINE)


@dataclass(frozen=True)
class KernelCounts:
    """How the kernels of some modules came to be ready: loaded from numba's cache or compiled.

    ``loaded`` and ``compiled`` count (kernel, argument types) pairs; ``seconds`` is the wall time,
    ``cpu_s`` the CPU time of the process that did it (NaN where not measured): on a loaded machine
    the wall time says more about the neighbours than about the kernels.
    """

    loaded: int
    compiled: int
    seconds: float
    cpu_s: float = float("nan")

    def __add__(self, other: "KernelCounts") -> "KernelCounts":
        return KernelCounts(self.loaded + other.loaded, self.compiled + other.compiled, self.seconds + other.seconds,
                            self.cpu_s + other.cpu_s)

    def describe(self) -> str:
        """``"31 loaded from numba's cache, 0 compiled, 1.2 s"`` (and ``", 1.0 s CPU"`` where measured)."""
        cpu = f", {self.cpu_s:.1f} s CPU" if self.cpu_s == self.cpu_s else ""
        return f"{self.loaded} loaded from numba's cache, {self.compiled} compiled, {self.seconds:.1f} s{cpu}"


def package_dirs(packages: Sequence[str] = PACKAGES) -> list[Path]:
    """The source directories of the installed ``packages`` (without importing them); missing ones left out."""
    found = []
    for name in packages:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            found.extend(Path(p).resolve() for p in spec.submodule_search_locations)
    return found


def _numba_files(packages: Sequence[str]) -> list[tuple[str, Path, bool]]:
    """(module name, source file, defines ``warm_up``) of every source of ``packages`` that imports numba.

    Read, not imported: the set-up's quick path imports no numba. Each package is paired with its
    own directories, so a missing package leaves no other's files misnamed.
    """
    found = []
    for name in packages:
        for root in package_dirs((name,)):
            for path in sorted(root.rglob("*.py")):
                text = path.read_text(encoding="utf-8", errors="replace")
                if _USES_NUMBA.search(text):
                    module = ".".join((name, *path.relative_to(root).with_suffix("").parts))
                    found.append((module, path, bool(_DEFINES_WARM_UP.search(text))))
    return found


def _kernel_modules_of(files: list[tuple[str, Path, bool]]) -> list[tuple[str, Path]]:
    # the biggest compile first: the pool's workers then finish at about the same time
    return sorted(((module, path) for module, path, warm in files if warm), key=lambda item: -item[1].stat().st_size)


def kernel_modules(packages: Sequence[str] = PACKAGES) -> list[tuple[str, Path]]:
    """(module name, source file) of every kernel module (see the module docstring), largest file first."""
    return _kernel_modules_of(_numba_files(packages))


def numba_sources(packages: Sequence[str] = PACKAGES) -> list[Path]:
    """Every source file of ``packages`` that imports numba (kernel modules and the kernels they call)."""
    return [path for _, path, _ in _numba_files(packages)]


def sources_stamp(sources: Iterable[Path]) -> str:
    """Hash of the sources' bytes and paths, with the Python and numba versions (numba not imported)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        numba_version = version("numba")
    except PackageNotFoundError:
        numba_version = "none"
    digest = hashlib.sha256(f"python {sys.version} numba {numba_version}\n".encode())
    for path in sorted(sources):
        digest.update(str(path).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def cache_folders(source: Path) -> list[Path]:
    """Where numba may keep the cache of ``source``: ``__pycache__`` beside it, and under ``NUMBA_CACHE_DIR``."""
    folders = [source.parent / "__pycache__"]
    user_dir = os.environ.get("NUMBA_CACHE_DIR")
    if user_dir:  # numba's UserProvidedCacheLocator: <folder name>_<sha1 of the absolute folder>
        folder = os.path.dirname(os.path.abspath(source))
        folders.append(Path(user_dir) / f"{os.path.basename(folder)}_{hashlib.sha1(folder.encode()).hexdigest()}")
    return folders


def cache_files(sources: Iterable[Path]) -> list[Path]:
    """numba's cache files (index and compiled code) of ``sources``, in every `cache_folders`."""
    return [cached for path in sources for folder in cache_folders(path) if folder.is_dir()
            for cached in folder.glob(f"{path.stem}.*") if cached.suffix in CACHE_SUFFIXES]


def purge_cache(sources: Iterable[Path]) -> int:
    """Remove numba's cache files of ``sources``; returns how many were removed."""
    removed = 0
    for path in cache_files(sources):
        path.unlink(missing_ok=True)
        removed += 1
    return removed


def dispatcher_counts(modules: Iterable[object]) -> tuple[int, int]:
    """(cache hits, cache misses) summed over the numba dispatchers defined in ``modules``."""
    from numba.core.dispatcher import Dispatcher

    hits = misses = 0
    for module in modules:
        for value in vars(module).values():
            if isinstance(value, Dispatcher) and getattr(value, "__module__", None) == module.__name__:
                stats = value.stats
                hits += sum(stats.cache_hits.values())
                misses += sum(stats.cache_misses.values())
    return hits, misses


def loaded_kernel_counts(packages: Sequence[str] = PACKAGES) -> tuple[int, int]:
    """`dispatcher_counts` over the modules of ``packages`` imported so far (numba imported only if they use it)."""
    if "numba" not in sys.modules:
        return 0, 0
    prefixes = tuple(f"{name}." for name in packages)
    return dispatcher_counts([module for name, module in list(sys.modules.items())
                              if module is not None and (name in packages or name.startswith(prefixes))])


def warm_up_module(name: str) -> KernelCounts:
    """Import kernel module ``name``, run its ``warm_up()``; what it loaded and compiled."""
    started, cpu_started = time.monotonic(), time.process_time()
    module = importlib.import_module(name)
    hits, misses = dispatcher_counts([module])
    module.warm_up()
    after_hits, after_misses = dispatcher_counts([module])
    return KernelCounts(after_hits - hits, after_misses - misses, time.monotonic() - started,
                        time.process_time() - cpu_started)


def warm_up_modules(names: Sequence[str], jobs: int = 1) -> dict[str, KernelCounts]:
    """`warm_up_module` of every name, in ``jobs`` processes; name -> what it loaded and compiled."""
    if jobs <= 1 or len(names) <= 1:
        return {name: warm_up_module(name) for name in names}
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn: a fresh interpreter per worker (no forked threads), each compiles whole modules
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(names)), mp_context=spawn) as pool:
        return dict(zip(names, pool.map(warm_up_module, names)))


def ensure_warm(stamp_file: Path | None, jobs: int, log=print, packages: Sequence[str] = PACKAGES,
                leave: Sequence[str] = ()) -> bool:
    """Warm up every kernel module whose kernels are not cached for the current sources; True if any ran.

    ``stamp_file`` holds the stamp of the sources the cache was made for. A stamp that differs (or
    none) first removes the cache files of every numba source of our packages (see the module
    docstring) and warms up every module; with the same stamp, only the kernel modules without
    cache files are (removed by hand, another ``NUMBA_CACHE_DIR``, left out before). Modules named
    by a prefix in ``leave`` are left out now (``./plen demo`` leaves the kernels its graph never
    loads to the next full set-up). The stamp is written after success.
    """
    files = _numba_files(packages)  # one read of the sources serves the stamp and the module list
    sources = [path for _, path, _ in files]
    stamp = sources_stamp(sources)
    modules = [(name, path) for name, path in _kernel_modules_of(files)
               if not any(name == prefix or name.startswith(prefix + ".") for prefix in leave)]
    previous = stamp_file.read_text().strip() if stamp_file is not None and stamp_file.is_file() else None
    if previous == stamp:
        modules = [(name, path) for name, path in modules if not cache_files([path])]
        if not modules:
            return False
    if stamp_file is not None:
        # no stamp until the new one is written: a set-up stopped midway (a module's kernels half cached, or the
        # cache of sources changed back since) leaves none, so the next one purges and compiles everything
        stamp_file.unlink(missing_ok=True)
    removed = purge_cache(sources) if previous != stamp else 0
    log(f"compiling the numba kernels of {len(modules)} modules in {min(jobs, len(modules))} process(es)"
        + (f" (removed {removed} cache files of changed sources)" if removed else "")
        + (f"; left for later: {', '.join(leave)}" if leave else ""))
    started = time.monotonic()
    parts = warm_up_modules([name for name, _ in modules], jobs)
    total = sum(parts.values(), KernelCounts(0, 0, 0.0, 0.0))
    slowest = ", ".join(f"{name} {counts.seconds:.0f} s ({counts.cpu_s:.0f} s CPU)"
                        for name, counts in sorted(parts.items(), key=lambda item: -item[1].seconds)[:3])
    ready = KernelCounts(total.loaded, total.compiled, time.monotonic() - started, total.cpu_s)
    log(f"kernels ready: {ready.describe()} (slowest: {slowest})")
    if stamp_file is not None:
        stamp_file.parent.mkdir(parents=True, exist_ok=True)
        stamp_file.write_text(stamp + "\n")
    return True


def main(argv: list[str] | None = None) -> int:
    """``python -m plen_locate.kernel_cache [--stamp FILE] [--jobs N] [--leave MODULE ...]``; the exit status."""
    parser = argparse.ArgumentParser(prog="python -m plen_locate.kernel_cache", description=__doc__.split("\n\n")[0])
    parser.add_argument("--stamp", type=Path, help="stamp file: skip when the kernel sources did not change")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="processes compiling (default: cores)")
    parser.add_argument("--leave", action="append", default=[], metavar="MODULE",
                        help="leave this kernel module (or package) for a later run (repeatable)")
    args = parser.parse_args(argv)
    ensure_warm(args.stamp, max(1, args.jobs), log=lambda line: print(f"plen: {line}", file=sys.stderr),
                leave=args.leave)
    return 0


if __name__ == "__main__":
    sys.exit(main())
