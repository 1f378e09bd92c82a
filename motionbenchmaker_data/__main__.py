"""``python -m motionbenchmaker_data {install,list,check}``: bad input exits 2 with a message, no traceback."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .errors import MBMDataError
from .install import install
from .store import data_home, list_indices, list_sets, problems_dir
from .validate import check_dataset


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m motionbenchmaker_data", description=__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_inst = sub.add_parser("install", help="check every file of a dataset, then install it into the data home")
    p_inst.add_argument("--source", required=True, help="folder, .zip/.tar.gz archive or http(s) URL")
    p_inst.add_argument("--dest", type=Path, default=None, help=f"data home (default {data_home()}, or $MBM_DATA_DIR)")
    p_inst.add_argument("--force", action="store_true", help="also remove installed sets the source does not have")
    p_inst.add_argument("--quiet", action="store_true", help="no per-set progress on stderr")
    p_list = sub.add_parser("list", help="print each installed set and its problem count")
    p_list.add_argument("--root", type=Path, default=None)
    p_check = sub.add_parser("check", help="parse every installed file again (after a suspected corruption)")
    p_check.add_argument("--root", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        t0 = time.perf_counter()
        if args.cmd == "install":
            counts = install(args.source, args.dest, force=args.force, progress=None if args.quiet else _say)
            print(f"installed {sum(counts.values())} problems in {len(counts)} sets into {args.dest or data_home()} "
                  f"(every file checked, {time.perf_counter() - t0:.0f} s)")
        elif args.cmd == "check":
            root = problems_dir(args.root).parent
            counts = check_dataset(root, _say)
            print(f"{root}: all {sum(counts.values())} problems of {len(counts)} sets read without error")
        else:
            counts = {s: len(list_indices(s, args.root)) for s in list_sets(args.root)}
        for name, n in counts.items():
            print(f"{name:28s} {n:5d}")
    except MBMDataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
