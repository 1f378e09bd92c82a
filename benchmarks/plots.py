"""Pictures of the benchmark tables (matplotlib, optional): Table II with its per-set breakdown, and Table I.

``save_table2_plot`` and ``save_table1_plot`` write a PNG from the result rows and return its path, or None
when matplotlib is not installed (``pip install matplotlib``; the tables and CSVs do not need it).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks import tables
from cdflow_drake.metrics import FIELD_ORDER, PLANNER_ORDER, SOLVER_ORDER, order


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _grouped_bars(ax, groups: list[str], series: dict[str, list[float]], ylabel: str) -> None:
    """Bars of every series side by side for each group (NaN: no bar)."""
    width = 0.8 / max(1, len(series))
    x = np.arange(len(groups))
    for i, (label, vals) in enumerate(series.items()):
        bars = ax.bar(x + (i - (len(series) - 1) / 2) * width, vals, width, label=label)
        ax.bar_label(bars, fmt="%.0f", fontsize=7, padding=1)
    ax.set_xticks(x, groups)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 110)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncols=min(len(series), 4), loc="upper center", bbox_to_anchor=(0.5, -0.08))


def save_table2_plot(
    summary_rows: Sequence[dict], per_set_rows: Sequence[dict], n_problems: dict[str, int], path: Path
) -> Path | None:
    """Success % per solver and field (one panel per planner), and per set (a heatmap per field), as a PNG.

    ``summary_rows`` and ``per_set_rows`` are the long rows of ``metrics.summary`` and ``metrics.per_set_stats``;
    ``n_problems`` maps each planner to its number of problems (for the titles).
    """
    plt = _pyplot()
    if plt is None or not summary_rows:
        return None
    stats = {(s["planner"], s["solver"], s["field"]): s for s in summary_rows}
    planners = order({k[0] for k in stats}, PLANNER_ORDER)
    fields = order({k[2] for k in stats}, FIELD_ORDER)
    sets = sorted({r["set"] for r in per_set_rows})
    columns = [(p, s) for p in planners for s in order({k[1] for k in stats if k[0] == p}, SOLVER_ORDER)]
    fig, axes = plt.subplots(
        2, max(len(planners), len(fields)), figsize=(4.5 * max(len(planners), len(fields)), 8.5), squeeze=False
    )
    for ax in axes.ravel():
        ax.set_visible(False)
    for i, p in enumerate(planners):
        ax = axes[0, i]
        ax.set_visible(True)
        solvers = [s for q, s in columns if q == p]
        series = {
            tables.FIELD_LABEL.get(f, f): [
                stats[(p, s, f)]["success_pct"] if (p, s, f) in stats else np.nan for s in solvers
            ]
            for f in fields
            if any((p, s, f) in stats for s in solvers)
        }
        _grouped_bars(ax, [tables.SOLVER_LABEL.get(s, s) for s in solvers], series, "success %")
        ax.set_title(f"{p} planner: success % ({n_problems.get(p, '?')} problems)")
    cell = {(r["set"], r["planner"], r["solver"], r["field"]): r["success_pct"] for r in per_set_rows}
    for j, f in enumerate(fields):
        ax = axes[1, j]
        ax.set_visible(True)
        grid = np.array([[cell.get((st, p, s, f), np.nan) for p, s in columns] for st in sets], dtype=float)
        im = ax.imshow(grid, vmin=0, vmax=100, cmap="RdYlGn", aspect="auto")
        for (a, b), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(b, a, f"{v:.0f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(columns)), [tables.SOLVER_LABEL.get(s, s) for _, s in columns], rotation=45, fontsize=8)
        ax.set_yticks(range(len(sets)), [s.removesuffix("_panda") for s in sets], fontsize=8)
        ax.set_title(f"{tables.FIELD_LABEL.get(f, f)}: success % per set")
    fig.colorbar(im, ax=axes[1, len(fields) - 1], fraction=0.05)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_table1_plot(
    table1_rows: Sequence[dict], category_rows: Sequence[dict], rows: Sequence[dict], path: Path
) -> Path | None:
    """Success % per field and placement category, and the step counts of the successful trials, as a PNG.

    ``table1_rows`` and ``category_rows`` are the CSV rows of ``tables.table1``; ``rows`` the trial rows (steps).
    """
    plt = _pyplot()
    if plt is None or not table1_rows:
        return None
    fields = [r["field"] for r in table1_rows]
    cats = [c for c in ("close", "regular", "singular") if any(r["category"] == c for r in category_rows)]
    groups = ["all", *cats]
    pct = {(r["field"], "all"): r["success_pct"] for r in table1_rows}
    pct.update({(r["field"], r["category"]): r["success_pct"] for r in category_rows})
    series = {tables.BUTTON_FIELD_LABEL.get(f, f): [pct.get((f, g), np.nan) for g in groups] for f in fields}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.8))
    _grouped_bars(a1, groups, series, "success %")
    a1.set_title(f"Button task: success % ({len({r['trial'] for r in rows})} placements)")
    steps = [[r["steps"] for r in rows if r["field"] == f and r.get("success")] for f in fields]
    a2.boxplot([s if s else [np.nan] for s in steps], showfliers=False)
    a2.set_xticks(range(1, len(fields) + 1), [tables.BUTTON_FIELD_LABEL.get(f, f) for f in fields], fontsize=8)
    a2.set_ylabel("steps to contact (successful trials)")
    a2.set_title("Steps (box: quartiles, whiskers: 1.5 IQR)")
    a2.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
