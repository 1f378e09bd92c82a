"""Results documents generated from result folders, never transcribed by hand.

    python -m benchmarks.report results/t2-paper-new results/t2-robust-new results/button --out docs/results.md
    python -m benchmarks.report results/t2-paper-new results/button --readme README.md

Each ``RUN_DIR`` is one of:

- a ``benchmarks.mbm`` folder (``results.jsonl`` + ``run.json``): Table II in the paper's layout (rows: solvers;
  for each field Succ. %, Track. rad, Opt Steps, the ``none`` null field included), the outcomes (reached goal,
  collision-free) and the per-set breakdown;
- a ``benchmarks.button`` folder (``trials.jsonl`` + ``run.json``): Table I and its per-category breakdown;
- a ``python -m cdflow_drake.evaluate --mbm --out FILE.json`` result (the JSON file, or a folder of them):
  the MBM check tables.

The document has one section per run: a provenance line (date, commit, machine, command, wall time, problem or
trial count, preset, planners, fields, solvers), a staleness line, the tables (computed with ``benchmarks.tables``
from the result lines) and a PNG (``benchmarks.plots``, in ``--png-dir``, linked relatively).

Staleness: a run is compared with the current code by hash. ``run.json`` records, for each invocation, the
SHA-256 of the source of every project module the run loaded (``modules``, in the main process and its workers:
``cdflow_drake.source_hashes``) and of the weights its learned fields loaded (``weights``). A module whose source
differs now, or that is gone, makes the run stale (the report's own modules, ``RENDER_MODULES``, excepted: the
tables are recomputed with them), and so does a weights file whose hash differs; a ``run.json`` without module or
weights hashes cannot be checked and says so ("rerun to check staleness"; these comparisons are
``cdflow_drake.provenance.check_modules`` and ``check_weights``). An mbm run's planner options are also
compared with today's preset of the same name. A stale run gets a ``STALE: ...`` line in the document and on
stderr.

``--readme FILE`` rewrites only the text between ``<!-- BEGIN report:table2 -->`` and ``<!-- END report:table2 -->``
(the headline Table II: the ``benchmarks.mbm`` runs with the shipped weights, one row group per preset) and
between ``<!-- BEGIN report:table1 -->`` and ``<!-- END report:table1 -->`` (Table I); every other byte of the file
stays as it was. Missing markers: an error, and the file is left untouched.

Bad input (a folder of no known kind, no ``run.json``, an empty or truncated ``.jsonl``) is an error that names
the file and the fix, with exit code 2.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shlex
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from benchmarks import tables
from benchmarks.common import UsageError, plot_message, run_cli
from cdflow_drake import metrics
from cdflow_drake.fields.registry import weights_of
from cdflow_drake.planners.registry import DEFAULT_PRESET, get_planner, planner_names, preset_of, preset_planners
from cdflow_drake.provenance import (
    check_modules,
    check_weights,
    commits_text,
    dates_text,
    duration_text,
    head_commit,
    invocations,
    machine_text,
    wall_seconds,
)
from cdflow_drake.result_log import read_strict

RENDER_MODULES = ("benchmarks.report", "benchmarks.tables", "benchmarks.plots", "benchmarks.peers", "cdflow_drake.metrics")
"""The report's own modules (what ``run.json``'s ``modules`` may list of them is not compared): it recomputes the
tables and plots with them, so their changes cannot make a run stale."""
MARKERS = ("table2", "table1")
OPTIONAL_MARKERS = ("peers",)
"""Filled when the file has them: ``peers`` (the planners side by side, ``benchmarks.peers``)."""


class ReportError(UsageError):
    """Bad report input (exit code 2, the message names the file and the fix)."""


# ----------------------------------------------------------------------------------------------- reading
@dataclass
class Run:
    """One result folder (or check file), read and checked.

    ``kind``: ``mbm``, ``button``, ``exact`` (``benchmarks.button_exact``) or ``check``; ``rows``: its result lines
    (mbm, button, exact) or, for a check, one
    ``{"file": Path, "doc": dict}`` per JSON file; ``meta``: its ``run.json`` ({} for a check).
    """

    path: Path
    kind: str
    rows: list[dict]
    meta: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    stale: list[tuple[str, str]] = field(default_factory=list)
    current: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def argv(self) -> list[str]:
        argv = self.meta.get("argv")
        if isinstance(argv, list):
            return [str(a) for a in argv]
        return shlex.split(str(self.meta.get("command", "")))

    @property
    def config(self) -> dict:
        return self.meta.get("config") or {}


def _rerun_hint(path: Path, meta: dict, module: str) -> str:
    cmd = meta.get("command")
    if cmd and "--resume" not in shlex.split(cmd):
        return f"rerun its command with --resume: `{cmd} --resume`"
    if cmd:
        return f"rerun its command: `{cmd}`"
    return f"rerun it with `python -m {module} ... --out {path} --resume` (the run's own options)"


def _read_run_json(path: Path, lines_file: str, module: str) -> dict:
    rj = path / "run.json"
    if not rj.is_file():
        raise ReportError(
            f"{rj} is missing: without it the run's commit, machine and options are unknown; rerun the benchmark "
            f"with --out {path} --resume (python -m {module} writes run.json beside {lines_file})"
        )
    try:
        meta = json.loads(rj.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ReportError(f"{rj} is not valid JSON ({exc}); rerun the benchmark with --out {path} --resume") from None
    if not isinstance(meta, dict):
        raise ReportError(f"{rj} is not a JSON object; rerun the benchmark with --out {path} --resume")
    return meta


def _is_check(doc) -> bool:
    return (
        isinstance(doc, dict)
        and isinstance(doc.get("args"), dict)
        and bool(doc["args"].get("mbm"))
        and isinstance(doc.get("results"), dict)
    )


def _read_check(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ReportError(
            f"{path} is not valid JSON ({exc}); rerun `python -m cdflow_drake.evaluate --mbm --out {path}`"
        ) from None
    return doc


def load_run(path: Path) -> Run:
    """Read a result folder (or an ``evaluate --mbm`` JSON file) and detect its kind; ``ReportError`` if bad."""
    from benchmarks import button, mbm
    from cdflow_drake.button import EXACT_KEYS

    path = Path(path)
    if not path.exists():
        raise ReportError(f"{path}: no such file or folder; pass the --out folder of a benchmark run")
    if path.is_file():
        doc = _read_check(path) if path.suffix == ".json" else None
        if not _is_check(doc):
            raise ReportError(
                f"{path}: not a result folder or an `evaluate --mbm` JSON file; pass the --out folder of "
                "python -m benchmarks.mbm or benchmarks.button, or the --out file of cdflow_drake.evaluate --mbm"
            )
        meta = doc.get("meta")
        return Run(path, "check", [{"file": path, "doc": doc}], meta if isinstance(meta, dict) else {})
    for lines_file, kind, module, required, keys in (
        ("results.jsonl", "mbm", "benchmarks.mbm", mbm.RESULT_KEYS, mbm.KEY_FIELDS),
        ("exact.jsonl", "exact", "benchmarks.button_exact", EXACT_KEYS, ("trial",)),
        ("trials.jsonl", "button", "benchmarks.button", button.TRIAL_KEYS, button.KEY_FIELDS),
    ):
        if (path / lines_file).is_file():
            meta = _read_run_json(path, lines_file, module)
            try:
                rows, dup = read_strict(path / lines_file, required, keys, _rerun_hint(path, meta, module))
            except ValueError as exc:
                raise ReportError(str(exc)) from None
            if kind == "mbm":  # the time split lives in extras.jsonl (results.jsonl keeps its keys)
                rows = mbm.with_extras(rows, path / mbm.EXTRAS_FILE, ("solver_time_s",))
            run = Run(path, kind, rows, meta)
            if dup:
                run.notes.append(f"{dup} duplicate line(s) ignored (the first of each key counts, as on --resume)")
            return run
    checks = []
    for f in sorted(path.glob("*.json")):
        doc = _read_check(f)
        if _is_check(doc):
            checks.append({"file": f, "doc": doc})
    if not checks:
        found = ", ".join(sorted(p.name for p in path.iterdir())[:8]) or "nothing"
        raise ReportError(
            f"{path}: no results.jsonl (benchmarks.mbm), trials.jsonl (benchmarks.button) or "
            f"`cdflow_drake.evaluate --mbm` JSON in it (found: {found}); pass the --out folder of a finished run"
        )
    meta = checks[0]["doc"].get("meta")  # run metadata; a file without it gets {} (check_staleness says so)
    return Run(path, "check", checks, meta if isinstance(meta, dict) else {})


# ----------------------------------------------------------------------------------------------- provenance
def _flag_values(argv: list[str], flag: str) -> list[str]:
    """The values after ``flag`` (``--flag a b``, ``--flag=a``; repeated flags add up)."""
    out: list[str] = []
    for i, a in enumerate(argv):
        if a == flag:
            for b in argv[i + 1 :]:
                if b.startswith("--"):
                    break
                out.append(b)
        elif a.startswith(flag + "="):
            out.append(a.split("=", 1)[1])
    return out


def run_preset(run: Run) -> str:
    """The ``--preset`` of an mbm run (``DEFAULT_PRESET`` when not given), with `` + --opt`` when ``--opt`` changed
    options."""
    vals = _flag_values(run.argv, "--preset")
    preset = vals[-1] if vals else DEFAULT_PRESET
    return preset + (" + --opt" if _flag_values(run.argv, "--opt") else "")


def run_weights(run: Run) -> dict[str, str]:
    """``--weights NET=PATH`` of the run: the weights other than the shipped ones (label -> path)."""
    out = {}
    items = _flag_values(run.argv, "--weights")
    if run.kind == "check":
        items = list(run.rows[0]["doc"]["args"].get("weights") or [])
    for item in items:
        label, _, p = str(item).partition("=")
        out[label] = p
    return out


def _ordered(rows: list[dict], column: str) -> list[str]:
    """The values of ``column`` (``field``, ``solver`` or ``planner``) in ``rows``, in the tables' order."""
    order = {"field": tables.FIELD_ORDER, "solver": tables.SOLVER_ORDER, "planner": tables.PLANNER_ORDER}[column]
    return tables._order({r[column] for r in rows}, order)


def provenance(run: Run) -> str:
    """One line: date, commit, machine, command, wall time, problems/trials and the run's choices (an mbm, button
    or exact run; a check's provenance is per file, ``_check_section``)."""
    meta = run.meta
    commit = commits_text(meta, dirty=True) or "not recorded"
    n_inv = len(invocations(meta))
    parts = [
        dates_text(meta),
        f"commit {commit}",
        machine_text(meta),
        f"wall {duration_text(wall_seconds(meta))}" + (f" over {n_inv} invocations" if n_inv > 1 else ""),
    ]
    if run.kind == "mbm":
        cfg = run.config
        problems = {(r["set"], r["index"]) for r in run.rows}
        n_sets = len({s for s, _ in problems})
        spec = (run.meta.get("selection") or {}).get("problems") or "all"
        parts += [
            f"{len(problems)} problems ({n_sets} set{'s' if n_sets != 1 else ''}, problems {spec}), {len(run.rows)} lines",
            f"preset {run_preset(run)}",
            f"planner {', '.join(_ordered(run.rows, 'planner'))}",
            f"fields {', '.join(_ordered(run.rows, 'field'))}",
            f"solvers {', '.join(_ordered(run.rows, 'solver'))}",
        ]
        if cfg.get("density") is not None:
            parts.append(f"{cfg['density']:g} points/m²")
        if "limit_time" in cfg:
            parts.append("no time limit" if cfg["limit_time"] is None else f"limit {cfg['limit_time']:g} s")
    elif run.kind == "exact":
        cfg = run.config
        parts += [f"{len(run.rows)} placements (seed {cfg.get('seed')})", f"fields {', '.join(cfg.get('fields') or [])}",
                  f"Algorithm 1 with {cfg.get('n_global')} global seeds per link group, step cap {cfg.get('max_step')} rad"]
    else:
        from benchmarks.button import describe_options

        n_trials = len({r["trial"] for r in run.rows})
        fields = tables._order({r["field"] for r in run.rows}, tuple(tables.BUTTON_FIELD_LABEL))
        parts += [f"{n_trials} placements, {len(run.rows)} trials", f"fields {', '.join(fields)}"]
        opts = describe_options(run.config)
        parts.append(f"options {opts}" if opts else "the paper's projection")
    weights = run_weights(run)
    if weights:
        parts.append("weights " + ", ".join(f"{k}={v}" for k, v in weights.items()))
    if meta.get("status") not in (None, "complete"):
        parts.append(f"status {meta['status']}")
    cmd = meta.get("command")
    parts.append(f"command `{cmd}`" if cmd else "command not recorded")
    return " · ".join(parts)


# ----------------------------------------------------------------------------------------------- staleness
def _used_weights(run: Run) -> list[str]:
    """The weights the run's fields load (``fields.registry.weights_of``): networks and ``--weights`` labels."""
    if run.kind == "check":
        fields = set(run.rows[0]["doc"].get("results", {}))
    elif run.kind == "exact":
        fields = set(run.config.get("fields") or [])
    else:
        fields = {r["field"] for r in run.rows}
    labels = run_weights(run)
    return sorted({w for f in fields if (w := weights_of(f, labels)) is not None})


def _preset_diffs(run: Run) -> list[str]:
    """Differences between the run's planner options and today's preset of the same name (every registered
    planner with presets that the run used)."""
    vals = _flag_values(run.argv, "--preset")
    preset = vals[-1] if vals else DEFAULT_PRESET
    overridden = {o.split("=", 1)[0].split(".")[-1] for o in _flag_values(run.argv, "--opt")}
    opts = run.config.get("options") or {}
    used = set(_ordered(run.rows, "planner"))
    diffs = []
    for planner in preset_planners():
        if planner not in used:
            continue
        spec = get_planner(planner)
        names = spec.preset_names()
        own = preset_of(planner, vals[-1] if vals else None)
        if own not in names:
            diffs.append(f"preset {preset!r} no longer exists (valid: {', '.join(names)})")
            continue
        now, had = spec.preset(own), opts.get(planner, {})
        for key in sorted((set(now) | set(had)) - overridden):
            if now.get(key) != had.get(key):
                diffs.append(f"{planner} preset {own!r} {key}: run {had.get(key)!r}, now {now.get(key)!r}")
    return diffs


def check_staleness(run: Run) -> None:
    """Fill ``run.stale`` (why the results may not hold for the current code, each ``(long, short)``) and
    ``run.current`` (what was checked and holds): its modules and its weights (``provenance.check_modules``,
    ``provenance.check_weights``) and, for an mbm run, its planner options against today's presets."""
    if run.kind == "check" and not run.meta:
        run.stale.append((
            "no commit, date or machine recorded (cdflow_drake.evaluate --mbm writes none), so it cannot be "
            "checked against the current code; rerun the check to be sure",
            "no commit recorded",
        ))
        return
    for stale, current in (
        check_modules(run.meta, RENDER_MODULES),
        check_weights(run.meta, _used_weights(run), run_weights(run)),
    ):
        run.stale += stale
        run.current += current
    if run.kind == "mbm":
        run.stale.extend((d, d) for d in _preset_diffs(run))


def staleness_line(run: Run, short: bool = False) -> str:
    """``STALE: ...`` (every reason; ``short``: a few words each) or ``Current: ...`` (what was checked)."""
    if run.stale:
        also = f". Checked and unchanged: {'; '.join(run.current)}" if run.current and not short else ""
        return "STALE: " + "; ".join(s[1] if short else s[0] for s in run.stale) + also
    return "Current: " + ("; ".join(run.current) if run.current else "nothing to compare")


# ----------------------------------------------------------------------------------------------- Markdown
def _num(x, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


TABLE2_MD = (("Succ. %", "succ_pct", ".1f"), ("Track. rad", "track_rad", ".2f"), ("Opt Steps", "opt_steps", ".0f"))
OUTCOMES_MD = (("Reached %", "reached_pct", ".1f"), ("Free %", "free_pct", ".1f"))


def _wide_md(csv_rows: list[dict], fields: list[str], columns, lead: list[tuple[str, str]]) -> str:
    """A ``tables.table2``-style wide table (CSV rows) as Markdown; ``lead``: (header, key) columns first."""
    header = [h for h, _ in lead] + [f"{tables.FIELD_LABEL.get(f, f)} {h}" for f in fields for h, _, _ in columns]
    body = []
    for r in csv_rows:
        line = [str(r.get(k, "")) for _, k in lead]
        for f in fields:
            line += [_num(r.get(f"{f}_{suffix}"), spec) for _, suffix, spec in columns]
        body.append(line)
    return md_table(header, body)


def _label_solvers(csv_rows: list[dict]) -> list[dict]:
    return [{**r, "solver_label": tables.SOLVER_LABEL.get(r["solver"], r["solver"])} for r in csv_rows]


def per_set_md(rows: list[dict]) -> str:
    """Per set success %, one table per planner: rows = sets, a column per field with every solver's value."""
    _, long = tables.per_set(rows)
    cell = {(r["set"], r["planner"], r["solver"], r["field"]): r for r in long}
    blocks = []
    for planner in _ordered(rows, "planner"):
        mine = [r for r in rows if r["planner"] == planner]
        fields = _ordered(mine, "field")
        solvers = _ordered(mine, "solver")
        sols = " / ".join(tables.SOLVER_LABEL.get(s, s) for s in solvers)
        header = ["Set", "Problems", *[f"{tables.FIELD_LABEL.get(f, f)} ({sols})" for f in fields]]
        body = []
        for st in sorted({r["set"] for r in mine}):
            n = len({r["index"] for r in mine if r["set"] == st})
            line = [st, str(n)]
            for f in fields:
                vals = [cell.get((st, planner, s, f)) for s in solvers]
                line.append(" / ".join("–" if v is None else f"{v['success_pct']:.0f}" for v in vals))
            body.append(line)
        blocks.append(f"Per set, success % ({planner} planner):\n\n" + md_table(header, body))
    return "\n\n".join(blocks)


def run_table_md(rows: list[dict], outcomes: bool = False) -> str:
    """Table II of one run's rows in the paper's layout (rows: (planner,) solver; per field Succ. %, Track. rad, Opt
    Steps; a note when its cells have different numbers of runs), or, with ``outcomes``, ``tables.outcomes``."""
    _, csv_rows = (tables.outcomes if outcomes else tables.table2)(rows)
    csv_rows = _label_solvers(csv_rows)
    fields = _ordered(rows, "field")
    lead = [("Planner", "planner")] * (len({r["planner"] for r in rows}) > 1) + [("Solver", "solver_label")]
    text = _wide_md(csv_rows, fields, OUTCOMES_MD if outcomes else TABLE2_MD, lead)
    ns = {r.get(f"{f}_n") for r in csv_rows for f in fields} - {None}
    if not outcomes and len(ns) > 1:
        text += f"\n\n(Cells have different numbers of runs, {min(ns)}..{max(ns)}: the run is incomplete.)"
    return text


def step_times_md(rows: list[dict]) -> str | None:
    """The median solver time per step (ms) of each (planner,) solver and field (``metrics.step_time_stats``), or
    None when the run recorded no solver times."""
    stats = metrics.step_time_stats(rows)
    if not stats:
        return None
    cell = {(s["planner"], s["solver"], s["field"]): s for s in stats}
    fields = _ordered(rows, "field")
    several = len({s["planner"] for s in stats}) > 1
    header = ["Planner"] * several + ["Solver", *[f"{tables.FIELD_LABEL.get(f, f)} ms/step" for f in fields]]
    body = []
    for planner in _ordered(rows, "planner"):
        for solver in _ordered([r for r in rows if r["planner"] == planner], "solver"):
            vals = [cell.get((planner, solver, f)) for f in fields]
            if all(v is None for v in vals):
                continue
            body.append([planner] * several + [tables.SOLVER_LABEL.get(solver, solver)]
                        + ["–" if v is None else f"{v['step_ms_median']:.2f}" for v in vals])
    return ("Step time (median over the runs of solver time / steps, ms; the field's time excluded):\n\n"
            + md_table(header, body))


def table1_md(rows: list[dict], settings: str = "", label_suffix: str = "") -> tuple[str, str]:
    """Table I and its per-category table as Markdown, from button trial rows."""
    _, t1, _, cat = tables.table1(rows, settings)
    body = [
        [
            tables.BUTTON_FIELD_LABEL.get(r["field"], r["field"]) + label_suffix,
            _num(r["success_pct"], ".1f") + " %",
            _num(r["avg_steps"], ".2f"),
            _num(r["query_time_ms"], ".3f"),
            str(r["n"]),
            str(r["timeouts"]),
        ]
        for r in t1
    ]
    main = md_table(["Method", "Success Rate", "Avg. Steps", "Query Time (ms)", "Trials", "Timeouts"], body)
    cats = [c for c in ("regular", "close", "singular") if any(r["category"] == c for r in cat)]
    cats += sorted({r["category"] for r in cat} - set(cats))
    by = {(r["field"], r["category"]): r for r in cat}
    cbody = []
    for r in t1:
        line = [tables.BUTTON_FIELD_LABEL.get(r["field"], r["field"])]
        for c in cats:
            s = by.get((r["field"], c))
            line.append("–" if s is None else f"{s['success_pct']:.1f} % ({_num(s['avg_steps'], '.2f')}), n={s['n']}")
        cbody.append(line)
    return main, md_table(["Method", *cats], cbody)


def _png(run: Run, png_dir: Path, out: Path, used: set[str]) -> str:
    """Make the run's PNG with benchmarks.plots; the Markdown line that shows it (or why there is none)."""
    from benchmarks import plots

    png_dir.mkdir(parents=True, exist_ok=True)
    stem = run.name
    k = 2
    while stem in used:
        stem, k = f"{run.name}-{k}", k + 1
    used.add(stem)
    if run.kind == "mbm":
        _, ps = tables.per_set(run.rows)
        planners = _ordered(run.rows, "planner")
        n_problems = {p: len({(r["set"], r["index"]) for r in run.rows if r["planner"] == p}) for p in planners}
        png = plots.save_table2_plot(tables.summary(run.rows), ps, n_problems, png_dir / f"{stem}-table2.png")
    else:
        _, t1, _, cat = tables.table1(run.rows)
        png = plots.save_table1_plot(t1, cat, run.rows, png_dir / f"{stem}-table1.png")
    if png is None:
        return plot_message(png, len(run.rows))
    rel = os.path.relpath(Path(png).resolve(), out.parent.resolve())
    return f"![{run.name}]({Path(rel).as_posix()})"


def _check_command(args: dict) -> str:
    parts = ["python -m cdflow_drake.evaluate --mbm"]
    for key in ("sets", "problems", "perturb", "sigma", "density", "sampling", "fields", "weights", "out"):
        v = args.get(key)
        if v is None or v == []:
            continue
        parts.append(f"--{key} {' '.join(map(str, v)) if isinstance(v, list) else v}")
    return " ".join(parts)


def _check_section(item: dict) -> str:
    from cdflow_drake.evaluate import mbm_markdown

    f: Path = item["file"]
    args, res = item["doc"]["args"], item["doc"]["results"]
    first = next(iter(res.values()))
    mtime = _dt.datetime.fromtimestamp(f.stat().st_mtime, _dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    sets = list(first.get("by_set", {}))
    meta = item["doc"].get("meta") if isinstance(item["doc"].get("meta"), dict) else None
    if meta:  # else the file's own date stands in, and commit and machine are unknown
        recorded = [dates_text(meta), f"commit {commits_text(meta) or 'not recorded'}", machine_text(meta),
                    f"wall {duration_text(wall_seconds(meta))}"]
    else:
        recorded = [f"file date {mtime} (no date recorded)", "commit not recorded", "machine not recorded"]
    prov = " · ".join(
        [
            *recorded,
            f"{len(sets)} sets, problems {args.get('problems')}",
            f"{first.get('configurations')} configurations ({args.get('perturb')} perturbations of σ "
            f"{args.get('sigma')} rad per waypoint)",
            f"{float(args.get('density', 0)):g} points/m² ({args.get('sampling', 'sampling not recorded')})",
            f"fields {', '.join(res)}",
            f"command (from its args) `{_check_command(args)}`",
        ]
    )
    return f"### {f.name}\n\n{prov}\n\n{mbm_markdown(res).rstrip()}"


def run_section(run: Run, png_dir: Path, out: Path, used: set[str]) -> str:
    """The Markdown section of one run: heading, provenance, staleness, tables, PNG."""
    title = {"mbm": "Table II (benchmarks.mbm)", "button": "Table I (benchmarks.button)",
             "check": "MBM check (cdflow_drake.evaluate --mbm)",
             "exact": "Table I reference, the exact CDF (benchmarks.button_exact)"}[run.kind]
    parts = [f"## {run.name}: {title}", f"`{run.path}`"]
    if run.kind != "check":
        parts.append(provenance(run))
    parts.append(("**" + staleness_line(run) + "**") if run.stale else staleness_line(run))
    parts += [f"Note: {n}" for n in run.notes]
    if run.kind == "mbm":
        parts += [run_table_md(run.rows), "Outcomes (Reached: final configuration within the goal tolerance; Free: the "
                  "executed path collision-free under Drake's dense check; success needs both):", run_table_md(run.rows, outcomes=True),
                  per_set_md(run.rows), _png(run, png_dir, out, used)]
        steps = step_times_md(run.rows) if len({r["solver"] for r in run.rows}) > 1 else None
        if steps is not None:
            parts.insert(-2, steps)
    elif run.kind == "button":
        from benchmarks.button import describe_options

        main, cats = table1_md(run.rows, describe_options(run.config))
        parts += [main, "By placement category: success % (avg. steps of the successful trials):", cats,
                  _png(run, png_dir, out, used)]
    elif run.kind == "exact":
        parts.append(exact_md(run))
    else:
        parts += [_check_section(item) for item in run.rows]
    return "\n\n".join(parts)


def exact_md(run: Run) -> str:
    """``benchmarks.button_exact``'s table: per placement category, the exact CDF beside the learned fields' first step."""
    from benchmarks.button_exact import format_cell
    from cdflow_drake.metrics import exact_reference_stats as summarise

    cfg = run.config
    fields = [f for f in cfg.get("fields", []) if run.rows and f"{f}_start" in run.rows[0]]
    lines = summarise(run.rows, fields, float(cfg.get("contact_tol", 0.005)), float(cfg.get("max_step", 1.5)))
    header = list(lines[0])
    return md_table(header, [[format_cell(line[k]) for k in header] for line in lines])


def document(runs: list[Run], png_dir: Path, out: Path, command: str, head: str | None,
             peer_runs: list[Run] | None = None) -> str:
    """The whole results document."""
    intro = (
        "# Results\n\n"
        f"Generated by `{command}` at commit `{(head or 'unknown')[:7]}` from the result folders below; do not "
        "edit it by hand, rerun the command. Metrics (from `benchmarks.tables`): Succ. % = goal reached and the "
        "path free under Drake's dense check; Track. rad = mean ||q_final - q_goal|| over all runs; Opt Steps = "
        "mean steps over all runs (reactive: control steps; trajopt, drake-kto: solver iterations). Table I: "
        "success over all trials, steps over the successful ones, query time = one field evaluation."
    )
    stale = [f"- `{r.path}`: {staleness_line(r, short=True)}" for r in runs if r.stale]
    summary = (
        "Stale runs (results that may not hold for the current code; the reasons in full in their sections):\n\n"
        + "\n".join(stale)
        if stale
        else "Every run matches the current code."
    )
    used: set[str] = set()
    peers = peers_section(runs if peer_runs is None else peer_runs)
    return "\n\n".join([intro, summary, *([peers] if peers else []), *[run_section(r, png_dir, out, used) for r in runs]]) + "\n"


def peers_section(runs: list[Run], heading: bool = True) -> str | None:
    """The planners side by side on their shared problems (``benchmarks.peers``), or None without a run of a
    field-less planner beside another planner."""
    from benchmarks import peers

    n, rows = peers.side_by_side(runs, run_preset) or (0, [])
    if not rows:
        return None
    mbm_runs = [r for r in runs if r.kind == "mbm"]
    if heading:  # the document: each run's provenance; the README block: the folders (provenance in the document)
        names = "; ".join(_short_provenance(r, "its section or docs/results.md") for r in mbm_runs)
    else:
        names = ", ".join(f"`{r.path}`" + (" (stale)" if r.stale else "") for r in mbm_runs)
    text = (
        f"On the {n} problems that every row below shares; success = goal reached and Drake's dense check passed; "
        "plan times over all runs of a row (each run's own machine load), path length (rad) over its successes."
        "\n\n" + md_table(list(peers.COLUMNS), rows) + f"\n\nFrom {names}."
    )
    return ("## Planners side by side (benchmarks.peers)\n\n" + text) if heading else text


# ----------------------------------------------------------------------------------------------- README
def _headline_runs(runs: list[Run], kind: str) -> tuple[list[Run], list[str]]:
    """The runs of ``kind`` that measure the shipped code, and notes on what is left out: a run whose ``--weights``
    replace a shipped field's (``cdflow=PATH``) entirely, the rows of labelled weights (``cdflow-old=PATH``)."""
    from cdflow_drake.fields.registry import LEARNED_WEIGHTS

    chosen, left = [], []
    for r in runs:
        if r.kind != kind:
            continue
        w = run_weights(r)
        other = ", ".join(f"{k}={v}" for k, v in w.items())
        if any(k in LEARNED_WEIGHTS or k in LEARNED_WEIGHTS.values() for k in w):
            left.append(f"`{r.path}` left out: other weights than the shipped ones ({other})")
            continue
        if w:
            left.append(f"`{r.path}`: the rows of {', '.join(sorted(w))} left out (other weights: {other})")
            r = replace(r, rows=[row for row in r.rows if row.get("field") not in w])
        chosen.append(r)
    return chosen, left


def _short_provenance(run: Run, details: str) -> str:
    commits = commits_text(run.meta) or "commit not recorded"
    mark = f" **{staleness_line(run, short=True)}** (details: {details})" if run.stale else ""
    wall = duration_text(wall_seconds(run.meta))
    return f"`{run.path}`, {dates_text(run.meta)}, commit {commits}, {machine_text(run.meta)}, {wall}{mark}"


def headline_table2(runs: list[Run], details: str = "docs/results.md") -> tuple[str | None, list[str]]:
    """The README's Table II: rows = (preset, planner, solver), one column group per field; a line per preset
    (its problems, runs and fields; the provenance is in ``details``, never in the README)."""
    from benchmarks.mbm import KEY_FIELDS

    chosen, notes = _headline_runs(runs, "mbm")
    if not chosen:
        return None, notes
    by_preset: dict[str, list[Run]] = {}
    for r in chosen:
        by_preset.setdefault(run_preset(r), []).append(r)
    presets = sorted(by_preset, key=lambda p: (p != DEFAULT_PRESET, p))
    fields = _ordered([row for r in chosen for row in r.rows], "field")
    multi_planner = len({row["planner"] for r in chosen for row in r.rows}) > 1
    csv_all, lines = [], []
    for preset in presets:
        seen: dict[tuple, dict] = {}
        for r in by_preset[preset]:
            for row in r.rows:
                key = tuple(row[k] for k in KEY_FIELDS)
                if key in seen:
                    notes.append(f"{preset}: {key} in more than one run; the first given counts")
                    continue
                seen[key] = row
        rows = list(seen.values())
        _, csv_rows = tables.table2(rows)
        for c in _label_solvers(csv_rows):
            csv_all.append({**c, "preset": preset})
        n = len({(row["set"], row["index"]) for row in rows})
        names = ", ".join(_ordered(rows, "field"))
        lines.append(f"- `{preset}`: {n} problems, {len(rows)} runs, fields {names} (provenance: {details})")
    lead = [("Preset", "preset"), *([("Planner", "planner")] if multi_planner else []), ("Solver", "solver_label")]
    text = _wide_md(csv_all, fields, TABLE2_MD, lead) + "\n\n" + "\n".join(lines)
    return text, notes


def headline_table1(runs: list[Run], details: str = "docs/results.md") -> tuple[str | None, list[str]]:
    """The README's Table I: the button runs' rows (settings in the method name), one provenance line each."""
    from benchmarks.button import describe_options

    chosen, notes = _headline_runs(runs, "button")
    if not chosen:
        return None, notes
    tables_md, lines = [], []
    for r in chosen:
        opts = describe_options(r.config)
        main, _ = table1_md(r.rows, opts, f" ({opts})" if opts and len(chosen) > 1 else "")
        tables_md.append(main)
        n_trials = len({row["trial"] for row in r.rows})
        lines.append(f"- {n_trials} placements{', ' + opts if opts else ''} (provenance: {details})")
    return "\n\n".join(tables_md) + "\n\n" + "\n".join(lines), notes


def marker_span(text: str, name: str, path: Path) -> tuple[int, int]:
    """(start, end) of the text between the ``name`` markers of ``text``; ``ReportError`` if absent or repeated."""
    begin, end = f"<!-- BEGIN report:{name} -->", f"<!-- END report:{name} -->"
    nb, ne = text.count(begin), text.count(end)
    if nb != 1 or ne != 1 or text.index(begin) > text.index(end):
        raise ReportError(
            f"{path}: expected one `{begin}` followed by one `{end}` (found {nb} and {ne}); add the two marker "
            f"lines where the table belongs; {path} was left untouched"
        )
    return text.index(begin) + len(begin), text.index(end)


def fill_markers(text: str, blocks: dict[str, str], path: Path) -> str:
    """``text`` with the text between each ``blocks`` marker pair replaced (every other byte kept)."""
    spans = {name: marker_span(text, name, path) for name in blocks}
    for name in sorted(blocks, key=lambda n: spans[n][0], reverse=True):
        a, b = spans[name]
        text = text[:a] + "\n" + blocks[name].strip("\n") + "\n" + text[b:]
    return text


def read_readme(path: Path) -> str:
    """The text of the ``--readme`` file, as it is (newlines too), once it is known to have the ``MARKERS``
    (``marker_span``); ``ReportError`` if it is missing or lacks one."""
    if not path.is_file():
        raise ReportError(f"--readme {path}: no such file")
    with open(path, encoding="utf-8", newline="") as fh:
        text = fh.read()
    for name in MARKERS:
        marker_span(text, name, path)
    return text


def update_readme(path: Path, runs: list[Run], out: Path, peer_runs: list[Run] | None = None) -> list[str]:
    """Fill the README's marker blocks from ``runs`` (linking the document ``out``); returns the notes (blocks
    left as they were, runs left out)."""
    text = read_readme(path)
    rel = Path(os.path.relpath(Path(out).resolve(), path.resolve().parent)).as_posix()
    details = f"[{rel}]({rel})"
    made = {"table2": headline_table2(runs, details), "table1": headline_table1(runs, details)}
    if any(f"<!-- BEGIN report:{name} -->" in text for name in OPTIONAL_MARKERS):
        made["peers"] = (peers_section(runs if peer_runs is None else peer_runs, heading=False), [])
    blocks, notes = {}, []
    what = {"table2": "benchmarks.mbm run with the shipped weights", "table1": "benchmarks.button run",
            "peers": f"run of a field-less planner ({', '.join(planner_names(takes_field=False))}) beside another"}
    for name, (block, n) in made.items():
        notes += n
        if block is None:
            notes.append(f"{path}: report:{name} left as it was (no {what[name]} given)")
            continue
        blocks[name] = (
            f"*Generated by `python -m benchmarks.report` from result folders (provenance, per-set tables and "
            f"plots: {details}); do not edit between the markers.*\n\n{block}"
        )
    new = fill_markers(text, blocks, path)
    if new != text:
        with open(path, "w", encoding="utf-8", newline="") as fh:
            fh.write(new)
    return notes


# ----------------------------------------------------------------------------------------------- main
def make_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                    help="result folders (benchmarks.mbm, benchmarks.button) or evaluate --mbm JSON files/folders")
    ap.add_argument(
        "--out", type=Path, default=Path("docs/results.md"), help="the Markdown document (default docs/results.md)"
    )
    ap.add_argument("--png-dir", type=Path, default=None,
                    help="where the PNGs go (default: beside --out, a folder named like it: docs/results)")
    ap.add_argument("--peers", nargs="+", type=Path, default=None, metavar="RUN_DIR",
                    help="benchmarks.mbm folders for the planners-side-by-side table only (default: the RUN_DIRs); "
                         "their own sections are not added")
    ap.add_argument("--readme", type=Path, default=None,
                    help="also fill this file's report:table2 / report:table1 marker blocks (nothing else changes)")
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(make_parser(), argv, _main)


def _main(args, argv) -> int:
    runs = [load_run(p) for p in args.runs]
    peer_runs = None if args.peers is None else [load_run(p) for p in args.peers]
    if args.readme is not None:
        read_readme(args.readme)  # a bad --readme is refused before anything is written
    shown = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
    command = " ".join(["python -m benchmarks.report", *(shlex.quote(a) for a in shown)])
    head = head_commit()
    for r in [*runs, *(peer_runs or [])]:
        check_staleness(r)
        if r.stale:
            print(f"report: {r.path}: {staleness_line(r)}", file=sys.stderr)
    out: Path = args.out
    png_dir = args.png_dir if args.png_dir is not None else out.with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    text = document(runs, png_dir, out, command, head, peer_runs)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    print(f"wrote {out} ({len(runs)} run(s), PNGs in {png_dir})", file=sys.stderr)
    if args.readme is not None:
        for note in update_readme(args.readme, runs, out, peer_runs):
            print(f"report: {note}", file=sys.stderr)
        print(f"filled the report markers of {args.readme}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
