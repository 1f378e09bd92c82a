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


class UsageError(ValueError):
    """A bad command line (reported with the valid choices, exit code 2)."""


def choose_names(
    values: list[str] | None,
    valid: tuple[str, ...] | list[str],
    what: str,
    default: tuple[str, ...] | list[str],
    alias=None,
) -> list[str]:
    """Names from repeated/comma-separated ``values`` (``all`` = every valid one), in order, without repeats.

    ``alias(part)`` may map a short name to a valid one (e.g. ``box`` -> ``box_panda``). An unknown name raises
    ``UsageError`` listing the valid ones.
    """
    if not values:
        return list(default)
    out: list[str] = []
    for v in values:
        for part in v.split(","):
            part = part.strip()
            if not part:
                continue
            if part == "all":
                out.extend(valid)
            elif part in valid:
                out.append(part)
            elif alias is not None and alias(part) in valid:
                out.append(alias(part))
            else:
                raise UsageError(f"unknown {what} {part!r}; valid {what}s: {', '.join(valid)} (or all)")
    return list(dict.fromkeys(out))


def run_cli(ap, argv, body, errors: tuple[type[BaseException], ...] = ()) -> int:
    """Parse ``argv`` with ``ap`` and run ``body(args, argv)``; usage errors (and ``errors``) exit 2, no traceback."""
    import sys

    args = ap.parse_args(argv)
    try:
        return body(args, argv)
    except UsageError as exc:
        ap.print_usage(sys.stderr)
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    except errors as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2


def use_weights(items) -> dict[str, str]:
    """Point the learned fields (this process and its workers) at other weights: ``["cdf=PATH", ...]``."""
    import os
    from pathlib import Path

    from cdflow_drake.fields.learned import WEIGHTS_ENV

    chosen = {}
    for item in items or ():
        net, sep, path = str(item).partition("=")
        if not sep or net not in WEIGHTS_ENV or not path:
            raise UsageError(f"bad --weights {item!r}: use cdf=PATH or cdflow=PATH")
        if not Path(path).is_file():
            raise UsageError(f"--weights {item}: no such file (a training run writes OUT/{net}.pt)")
        chosen[net] = str(Path(path).resolve())
    for net, path in chosen.items():
        os.environ[WEIGHTS_ENV[net]] = path
    return chosen
