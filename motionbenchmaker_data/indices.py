"""Problem indices from a command line's ``--problems`` text."""

from __future__ import annotations


def parse_indices(spec: str | None, available: list[int]) -> list[int]:
    """Problem indices from ``"1-20"``, ``"1,5,7"`` or ``"1-5,9"`` (None, ``""`` or ``"all"``: all ``available``).

    Raises ``ValueError`` for text that is not such a list, an empty range and indices not in ``available``.
    """
    if spec is None or spec in ("", "all"):
        return list(available)
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        try:
            a, b = (int(x) for x in part.split("-", 1)) if "-" in part else (int(part), int(part))
        except ValueError:
            raise ValueError(f"bad --problems {spec!r}: use e.g. 1-20 or 1,5,7") from None
        if a > b:
            raise ValueError(f"bad --problems {spec!r}: the range {part} is empty (write it low-high: {b}-{a})")
        out.extend(range(a, b + 1))
    missing = sorted(set(out) - set(available))
    if missing:
        raise ValueError(f"problems {missing[:5]} are not installed (available {available[0]}-{available[-1]})")
    return sorted(set(out))
