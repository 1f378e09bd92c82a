"""Resumable results on disk: an append-only JSON-lines file with one line per key, and atomic JSON files.

``ResultLog`` is what every resumable command writes its results with (``benchmarks.mbm``'s ``results.jsonl``,
``benchmarks.button``'s ``trials.jsonl``, ``evaluate --mbm``'s per-problem counts, ``visited.jsonl``): every line is
written with one ``write``, then flushed and fsync'ed, so a SIGKILL loses at most the work in flight; ``load``
reads the lines back on resume, tolerates a truncated last line (it is cut off before appending) and skips (and
counts) unreadable or duplicate lines, the first line of a key being the one that counts. ``latest_lines`` reads
a file of diagnostics where the last line of a key counts instead. ``write_json_atomic`` writes a JSON file via a
temporary file and a rename. Both writers write strict JSON (``clean_json``). ``read_strict`` reads a finished
log for a report: any bad line is an error naming the file, the line and the repair.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any


def clean_json(value: Any) -> Any:
    """``value`` with non-finite floats as None and numpy scalars/arrays as Python types (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): clean_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean_json(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, str | bytes):  # numpy scalar or array
        return clean_json(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_line(row: dict) -> str:
    """``row`` as one line of strict JSON (``clean_json``), newline included."""
    return json.dumps(clean_json(row), allow_nan=False, separators=(", ", ": ")) + "\n"


class ResultLog:
    """An append-only results file keyed by ``key_fields``.

    Args:
        path: the ``.jsonl`` file.
        key_fields: the fields that identify a line (e.g. set, index, solver, field, planner).
        required: fields a line must have to count (default ``key_fields``).
    """

    def __init__(self, path: Path, key_fields: Sequence[str], required: Sequence[str] | None = None) -> None:
        self.path = Path(path)
        self.key_fields = tuple(key_fields)
        self.required = tuple(required or key_fields)
        self.rows: dict[tuple, dict] = {}
        self.n_bad = 0
        self.n_duplicates = 0
        self.truncated_bytes = 0
        self._fh = None

    def key(self, row: dict) -> tuple:
        return tuple(row[k] for k in self.key_fields)

    def _valid(self, row) -> bool:
        return isinstance(row, dict) and all(k in row for k in self.required)

    def load(self) -> dict[tuple, dict]:
        """Read the existing lines (if any); cut off a truncated last line. Returns key -> row."""
        self.rows = {}
        if not self.path.exists():
            return self.rows
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1  # bytes up to and including the last newline
        tail = data[end:]
        lines = data[:end].split(b"\n")[:-1]
        if tail.strip():
            # A last line without its newline: a write cut short (or, rarely, complete but for the newline).
            try:
                row = json.loads(tail)
            except ValueError:
                row = None
            if self._valid(row):
                lines.append(tail)
                with open(self.path, "ab") as f:
                    f.write(b"\n")
                    f.flush()
                    os.fsync(f.fileno())
            else:
                self.truncated_bytes = len(tail)
                with open(self.path, "r+b") as f:
                    f.truncate(end)
                    f.flush()
                    os.fsync(f.fileno())
        elif tail:
            with open(self.path, "r+b") as f:  # stray whitespace after the last newline
                f.truncate(end)
        for raw in lines:
            if not raw.strip():
                continue
            try:
                row = json.loads(raw)
            except ValueError:
                self.n_bad += 1
                continue
            if not self._valid(row):
                self.n_bad += 1
                continue
            k = self.key(row)
            if k in self.rows:
                self.n_duplicates += 1
                continue
            self.rows[k] = row
        return self.rows

    def __contains__(self, key: tuple) -> bool:
        return key in self.rows

    def open(self) -> ResultLog:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a", encoding="utf-8")
        return self

    def write(self, row: dict) -> bool:
        """Append ``row`` (durably). A key already present is not written again (returns False)."""
        k = self.key(row)
        if k in self.rows:
            self.n_duplicates += 1
            return False
        line = json_line(row)
        if self._fh is None:
            self.open()
        self._fh.write(line)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.rows[k] = row
        return True

    def remove(self, keys: Iterable[tuple], backup: Path | None = None) -> list[dict]:
        """Take the lines with ``keys`` out of the file, appending them to ``backup`` first (if given); the
        file is rewritten via a temporary file and a rename. Returns the removed rows (file order)."""
        drop = set(keys) & set(self.rows)
        if not drop:
            return []
        removed = [r for k, r in self.rows.items() if k in drop]
        self.close()
        if backup is not None:
            with open(backup, "a", encoding="utf-8") as f:
                f.writelines(json_line(r) for r in removed)
                f.flush()
                os.fsync(f.fileno())
        self.rows = {k: r for k, r in self.rows.items() if k not in drop}
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.writelines(json_line(r) for r in self.rows.values())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        return removed

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> ResultLog:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


def latest_lines(path: Path, key_fields: Sequence[str]) -> dict[tuple, dict]:
    """A JSON-lines file where a later line of a key replaces an earlier one (diagnostics such as
    ``benchmarks.mbm``'s ``extras.jsonl``): key -> the last line of that key. Lines that do not parse (e.g. one cut
    off by a killed run) or lack a key field are skipped; a missing file gives {}."""
    out: dict[tuple, dict] = {}
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError:
        return out
    for line in lines:
        try:
            row = json.loads(line)
            out[tuple(row[k] for k in key_fields)] = row
        except (ValueError, KeyError, TypeError):
            continue
    return out


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` via a temporary file and a rename (never a half-written file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(clean_json(obj), f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_strict(path: Path, required: tuple[str, ...], keys: tuple[str, ...], hint: str) -> tuple[list[dict], int]:
    """The lines of a results file, strictly: (rows, number of duplicate keys dropped, the first kept).

    Raises ``ValueError`` for an empty file, a line that is not JSON (a truncated last line included) and a
    line without the ``required`` keys; ``hint`` says how to repair the run.
    """
    data = path.read_bytes()
    if not data.strip():
        raise ValueError(f"{path} is empty: the run wrote no result lines; {hint}")
    rows: dict[tuple, dict] = {}
    duplicates = 0
    lines = data.split(b"\n")
    for n, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        try:
            row = json.loads(raw)
        except ValueError:
            last = n == len(lines) or not any(x.strip() for x in lines[n:])
            what = "is truncated (the run was stopped mid-write)" if last else "is not valid JSON"
            raise ValueError(
                f"{path} line {n} {what}: {raw[:60].decode('utf-8', 'replace')!r}...; {hint} "
                "(--resume cuts off a truncated last line and reruns it)"
            ) from None
        if not isinstance(row, dict) or any(k not in row for k in required):
            missing = [k for k in required if not isinstance(row, dict) or k not in row]
            raise ValueError(
                f"{path} line {n} lacks the key(s) {', '.join(missing)} (expected: {', '.join(required)}); "
                f"the file is not a complete result log of this version: {hint}"
            )
        key = tuple(row[k] for k in keys)
        if key in rows:
            duplicates += 1
            continue
        rows[key] = row
    return list(rows.values()), duplicates
