"""Helpers shared by the benchmark scripts."""

from __future__ import annotations


def plot_message(png, n_rows: int) -> str:
    """What the scripts print about their plot: its path, or why there is none."""
    if png:
        return f"Plot: {png}"
    return "(no plot: no results)" if n_rows == 0 else "(no plot: pip install matplotlib)"


_WARM: set[str] = set()


def warm_up(name: str, field, q) -> None:
    """Evaluate ``field`` once at ``q`` (7,), untimed, the first time this process builds a field called ``name``.

    The first query of a process compiles the numba kernels (or loads them from numba's disk cache) and fills
    torch's caches; benchmarks call this so that one-time cost does not enter their query times.
    """
    if name not in _WARM:
        field.evaluate(q)
        _WARM.add(name)


class UsageError(ValueError):
    """A bad command line (reported with the valid choices, exit code 2)."""


def preflight_fields(names, scene) -> None:
    """Build each field of ``names`` once on ``scene`` before any work starts; a field that cannot be built (e.g. a
    learned one before its weights exist) raises ``UsageError``."""
    from cdflow_drake.fields import make_field

    for name in names:
        try:
            make_field(name, scene)
        except Exception as exc:
            raise UsageError(f"field {name!r} is not available: {type(exc).__name__}: {exc}") from None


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
    """``cdflow_drake.fields.use_weights`` (other weights for this process and its workers), bad items as a
    ``UsageError``."""
    from cdflow_drake.fields.registry import use_weights as use

    try:
        return use(items)
    except ValueError as e:
        raise UsageError(str(e)) from None


def add_weights_option(ap) -> None:
    """``--weights NET=PATH ...`` (other weights than the shipped ones; see ``use_weights``)."""
    ap.add_argument(
        "--weights",
        nargs="+",
        default=[],
        metavar="NET=PATH",
        help="other weights than the shipped ones, e.g. cdflow=runs/cdflow/cdflow.pt (NET: cdf, cdflow), or "
        "LABEL=PATH: a field named LABEL with those weights, beside the shipped ones (e.g. cdflow-old=OLD/cdflow.pt)",
    )


def add_execution_options(ap, executors: tuple[str, ...] | list[str]) -> None:
    """``--workers --executor --ray-address --threads --weights`` (how and where the work units run)."""
    ap.add_argument(
        "--workers", type=int, default=None, help="parallel workers (default: CPU count; 0: in this process)"
    )
    ap.add_argument("--executor", default="process", help=f"{' | '.join(executors)} (default process)")
    ap.add_argument(
        "--ray-address", default=None, help="Ray cluster address for --executor ray (default: a local instance)"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch/BLAS threads per worker (default 1)")
    add_weights_option(ap)


def add_output_options(ap, default_out: str, lines_file: str) -> None:
    """``--out --resume --overwrite --report --no-progress --quiet`` (where results go, resuming them)."""
    from pathlib import Path

    ap.add_argument("--out", type=Path, default=Path(default_out), help=f"output folder (default {default_out})")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out: only the missing lines run")
    ap.add_argument("--overwrite", action="store_true", help=f"delete an existing {lines_file} in --out first")
    ap.add_argument("--report", action="store_true", help="only print/save the tables of the existing results")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--quiet", action="store_true", help="print no tables")
