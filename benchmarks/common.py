"""Helpers shared by the benchmark scripts."""

from __future__ import annotations


def parse_indices(spec: str | None, available: list[int]) -> list[int]:
    """Problem indices from ``"1-20"``, ``"1,5,7"`` or ``"1-5,9"`` (None: all ``available``)."""
    if spec is None or spec in ("", "all"):
        return list(available)
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ValueError(f"bad --problems {spec!r}: use e.g. 1-20 or 1,5,7") from None
    missing = sorted(set(out) - set(available))
    if missing:
        raise ValueError(f"problems {missing[:5]} are not installed (available {available[0]}-{available[-1]})")
    return sorted(set(out))
