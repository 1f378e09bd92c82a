"""Two result folders line by line on every key but the times: are a restructuring's outcomes unchanged?

    python -m research.tools.compare_runs results/before results/after

Reads ``results.jsonl`` (``benchmarks.mbm``) or ``trials.jsonl`` (``benchmarks.button``) of each folder, matches the
lines by their key fields, and prints per field how many lines are identical and which keys differ.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

TIME_KEYS = {"plan_time_s", "field_time_s", "query_time_ms", "time_s"}
KEYS = {"results.jsonl": ("set", "index", "solver", "field", "planner"), "trials.jsonl": ("field", "trial")}


def read(folder: Path) -> tuple[dict[tuple, dict], tuple[str, ...]]:
    for name, keys in KEYS.items():
        f = folder / name
        if f.is_file():
            rows = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
            return {tuple(r[k] for k in keys): r for r in rows}, keys
    raise SystemExit(f"{folder}: no results.jsonl or trials.jsonl")


def compare(a: Path, b: Path) -> dict:
    ra, _ = read(a)
    rb, _ = read(b)
    same, total, differ = Counter(), Counter(), defaultdict(Counter)
    for k in sorted(set(ra) & set(rb), key=str):
        f = ra[k]["field"]
        total[f] += 1
        d = [x for x in sorted(set(ra[k]) | set(rb[k])) if x not in TIME_KEYS and ra[k].get(x) != rb[k].get(x)]
        if d:
            differ[f].update(d)
        else:
            same[f] += 1
    return {"only_a": len(set(ra) - set(rb)), "only_b": len(set(rb) - set(ra)),
            "fields": {f: {"identical": same[f], "lines": total[f], "differing_keys": dict(differ[f])} for f in total}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    print(json.dumps(compare(**vars(ap.parse_args(argv))), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
