"""The set-up's kernel warm-up (plen_locate.kernel_cache): it covers what the ETC locator compiles when it is
built and on its first frames, and a changed source is recompiled, also a callee in another file."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from plen_locate import kernel_cache

# a kernel module (warm_up, calling a kernel of another file) and the file it calls
CALLER = '''
from numba import njit

from kcprobe.callee import constant


@njit(cache=True)
def caller(x):
    return x + constant()


def warm_up():
    caller(1.0)
'''
CALLEE = '''
from numba import njit


@njit(cache=True)
def constant():
    return {value}.0
'''
RUN = '''
import sys
from pathlib import Path
from plen_locate.kernel_cache import ensure_warm
ran = ensure_warm(Path(sys.argv[1]), jobs=1, log=lambda line: None, packages=("kcprobe",))
from kcprobe.caller import caller
print(int(ran), caller(1.0))
'''


def _write_probe_package(root, value: int) -> None:
    package = root / "kcprobe"
    package.mkdir(exist_ok=True)
    (package / "__init__.py").write_text("")
    (package / "caller.py").write_text(CALLER)
    (package / "callee.py").write_text(CALLEE.format(value=value))


def _run_probe(root, stamp) -> tuple[int, float]:
    env = dict(os.environ, PYTHONPATH=f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    env.pop("NUMBA_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", RUN, str(stamp)], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    ran, value = out.stdout.split()
    return int(ran), float(value)


def test_a_changed_callee_in_another_file_is_recompiled_not_loaded_stale(tmp_path):
    stamp = tmp_path / "stamp"
    _write_probe_package(tmp_path, 1)
    assert _run_probe(tmp_path, stamp) == (1, 2.0)  # compiled, stamped
    assert _run_probe(tmp_path, stamp) == (0, 2.0)  # nothing changed: skipped, loaded from the cache
    assert kernel_cache.cache_files([tmp_path / "kcprobe" / "caller.py"])
    _write_probe_package(tmp_path, 5)  # only the callee's file changes: numba would keep the caller's old code
    assert _run_probe(tmp_path, stamp) == (1, 6.0)


LEAVE_RUN = '''
import sys
from pathlib import Path
from plen_locate.kernel_cache import ensure_warm
lines = []
ran = ensure_warm(Path(sys.argv[1]), jobs=1, log=lines.append, packages=("kcprobe",), leave=sys.argv[2:])
print(int(ran), lines[0] if lines else "-")
'''


def test_a_left_module_is_compiled_by_the_next_run_alone(tmp_path):
    stamp = tmp_path / "stamp"
    _write_probe_package(tmp_path, 1)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    env.pop("NUMBA_CACHE_DIR", None)

    def run(*leave: str) -> str:
        out = subprocess.run([sys.executable, "-c", LEAVE_RUN, str(stamp), *leave], env=env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    (tmp_path / "kcprobe" / "other.py").write_text(CALLER.replace("caller(", "other("))
    caller, other = (tmp_path / "kcprobe" / f"{name}.py" for name in ("caller", "other"))
    first = run("kcprobe.other")  # ./plen demo: the modules its nodes load
    assert first.startswith("1 compiling the numba kernels of 1 modules") and "left for later: kcprobe.other" in first
    assert kernel_cache.cache_files([caller]) and not kernel_cache.cache_files([other])
    assert run().startswith("1 compiling the numba kernels of 1 modules")  # the next full set-up: the left one only
    assert kernel_cache.cache_files([other])
    assert run() == "0 -"


def test_a_set_up_stopped_midway_leaves_no_stamp(tmp_path, monkeypatch):
    stamp = tmp_path / "stamp"
    stamp.write_text("stamp of other sources\n")
    _write_probe_package(tmp_path, 1)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)

    def stopped(*_args):
        raise KeyboardInterrupt  # a set-up stopped while compiling
    monkeypatch.setattr(kernel_cache, "warm_up_modules", stopped)
    try:
        kernel_cache.ensure_warm(stamp, jobs=1, log=lambda line: None, packages=("kcprobe",))
    except KeyboardInterrupt:
        pass
    assert not stamp.exists()  # the next set-up purges and compiles everything


def test_cache_files_and_purge_touch_only_the_given_sources(tmp_path, monkeypatch):
    from numba.core.caching import _CacheLocator

    source, other = tmp_path / "mod.py", tmp_path / "other.py"
    source.write_text("x = 1\n")
    other.write_text("y = 1\n")
    user_dir = tmp_path / "numba_cache"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(user_dir))
    # numba's own rule for where NUMBA_CACHE_DIR keeps a source's cache
    mirrored = user_dir / _CacheLocator.get_suitable_cache_subpath(str(source))
    assert kernel_cache.cache_folders(source) == [tmp_path / "__pycache__", mirrored]
    for folder in (tmp_path / "__pycache__", mirrored):
        folder.mkdir(parents=True)
        for name in ("mod.kernel-3.py311.nbi", "mod.kernel-3.py311.1.nbc", "mod.cpython-311.pyc",
                     "other.kernel-1.py311.nbi"):
            (folder / name).write_text("")
    assert sorted(p.name for p in kernel_cache.cache_files([source])) == sorted(
        ["mod.kernel-3.py311.nbi", "mod.kernel-3.py311.1.nbc"] * 2)
    assert kernel_cache.purge_cache([source]) == 4
    assert kernel_cache.cache_files([source]) == []
    assert len(kernel_cache.cache_files([other])) == 2
    before = kernel_cache.sources_stamp([source, other])
    source.write_text("x = 2\n")
    assert kernel_cache.sources_stamp([source, other]) != before


def test_the_kernel_modules_are_the_etc_steps_and_the_refocus_kernels():
    names = {name for name, _ in kernel_cache.kernel_modules()}
    assert {f"plen_locate.etc.{step}" for step in ("frame_pass", "lenses", "grouping", "completion", "triangulation",
                                                   "merge")} | {"plen_locate.refocus.kernels"} <= names
    assert "plen_locate.kernel_cache" not in names


def _signatures() -> dict[str, set]:
    from numba.core.dispatcher import Dispatcher

    found = {}
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith(kernel_cache.PACKAGES):
            continue
        for value in vars(module).values():
            if isinstance(value, Dispatcher):
                found[f"{value.__module__}.{value.__name__}"] = set(value.signatures)
    return found


def test_the_warm_up_compiles_every_kernel_signature_the_etc_locator_uses():
    from etc_synthetic import particles_in_view, small_setup
    from plen_locate.etc.config import EtcConfig
    from plen_locate.etc.locator import EtcLocator

    setup = small_setup()
    rng = np.random.default_rng(7)
    white = setup.camera.render_white(np.random.default_rng(8), bit_depth=8)
    kernel_cache.warm_up_modules([name for name, _ in kernel_cache.kernel_modules(("plen_locate",))])
    warmed = _signatures()  # before the locator is built: what it compiles when built counts too
    locator = EtcLocator(setup.calibration, white.astype(np.float64), EtcConfig())
    for bit_depth in (8, 16):  # mono8 and mono16 frames
        frame = setup.camera.render(particles_in_view(setup, 30, rng), rng, bit_depth).image
        assert locator.locate(frame).shape[0] > 0
    after = _signatures()
    new = {name: after[name] - warmed.get(name, set()) for name in after if after[name] - warmed.get(name, set())}
    assert not new, f"compiled on the first frames, not by the warm-up: {new}"
