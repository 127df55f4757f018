"""recover: rewrite the intact messages of a truncated MCAP bag (or a killed recorder's open segment).

    recover BAG [-o OUT]      a bag directory or .mcap file -> a readable bag OUT (default BAG_recovered)
    recover RECORDING         every broken segment of a split recording is rewritten in place
                              (the broken one is kept beside it as SEGMENT.broken)

Reads the MCAP record stream from the start without its summary section (`plen_locate.bags.McapSalvage`)
up to the first incomplete record, and writes those messages into a new, closed bag. Says per file how
many messages were kept and how many bytes were lost. Exit status 0 when something was recovered (or
nothing needed it), 2 when nothing could be read.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from plen_locate.bags import (
    STORAGE_PLUGINS,
    BagError,
    BagWriter,
    McapSalvage,
    bag_paths,
    is_readable,
    mcap_files,
    typestore,
)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``recover``."""
    parser = argparse.ArgumentParser(prog="recover", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    parser.add_argument("path", type=Path, help="bag directory, .mcap file or split recording")
    parser.add_argument("-o", "--output", type=Path, help="bag to write (one bag only; default PATH_recovered)")
    return parser


def recover_bag(source: Path, output: Path) -> str:
    """Write the intact messages of the MCAP file(s) of ``source`` into a new bag ``output``; a report line.

    Raises `BagError` when nothing in ``source`` is intact, FileExistsError when ``output`` exists.
    """
    if output.exists():
        raise FileExistsError(f"{output} exists: give another --output")
    files = mcap_files(source)
    if not files:
        raise BagError(f"{source}: no .mcap file to recover")
    store = typestore()
    writer = BagWriter(output, version=9, storage_plugin=STORAGE_PLUGINS["mcap"])
    writer.open()
    lines, written = [], 0
    try:
        connections: dict = {}
        for path in files:
            salvage = McapSalvage(path)
            for message in salvage:
                if message.topic not in connections:
                    connections[message.topic] = writer.add_connection(message.topic, message.msgtype,
                                                                       typestore=store)
                writer.write(connections[message.topic], message.log_time_ns, message.rawdata)
                written += 1
            lines.append(salvage.summary().replace("; `recover` rewrites a readable bag", ""))
    finally:
        writer.close()
    if not written:
        shutil.rmtree(output, ignore_errors=True)
        raise BagError(f"{source}: nothing in it is intact ({'; '.join(lines)})")
    return "\n".join(lines) + f"\nrecover: wrote {written} messages to {output}"


def main(argv: list[str] | None = None) -> int:
    """Run ``recover``; see the module docstring."""
    args = build_parser().parse_args(argv)
    path = args.path
    try:
        if not path.exists():
            raise BagError(f"{path}: no such file or directory")
        bags = bag_paths(path)
        broken = [bag for bag in bags if mcap_files(bag) and not is_readable(bag)]
        if not broken:
            print(f"recover: {path}: {len(bags)} bag(s), all readable: nothing to recover", file=sys.stderr)
            return 0
        if bags == [path]:  # one bag: written beside it
            output = args.output or path.with_name(path.name.removesuffix(".mcap") + "_recovered")
            print(recover_bag(path, output), file=sys.stderr)
            return 0
        if args.output is not None:
            raise BagError("--output is for one bag; a split recording's broken segments are rewritten in place")
        for segment in broken:
            kept = segment.with_name(segment.name + ".broken")
            segment.rename(kept)
            print(recover_bag(kept, segment), file=sys.stderr)
        return 0
    except (BagError, OSError) as error:
        print(f"recover: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
