"""``python -m motionbenchmaker_data {install,list}``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import MBMDataError
from .install import install
from .store import data_home, list_indices, list_sets


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m motionbenchmaker_data", description=__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_inst = sub.add_parser("install", help="install a dataset into the data home")
    p_inst.add_argument("--source", required=True, help="folder, .zip/.tar.gz archive or http(s) URL")
    p_inst.add_argument("--dest", type=Path, default=None, help=f"data home (default {data_home()}, or $MBM_DATA_DIR)")
    p_inst.add_argument("--force", action="store_true", help="replace an existing installation")
    p_list = sub.add_parser("list", help="print each installed set and its problem count")
    p_list.add_argument("--root", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        if args.cmd == "install":
            counts = install(args.source, args.dest, force=args.force)
            print(f"installed {sum(counts.values())} problems in {len(counts)} sets into {args.dest or data_home()}")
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
