"""CSV form of fitting datasets: one long table with a ``run`` column, or one file per run.

Each row is one record, told apart by the ``kind`` column, so a file carries the whole
run losslessly (commanded path, samples, outcome) and an error can name its row:

    run,kind,length_mm,curvature_per_mm,spinning,depth_mm,force_mN,shear_status,shear_depth_mm,final_depth_mm
    run-001,segment,42.5,0,true,,,,,
    run-001,segment,107.5,0.018,false,,,,,
    run-001,sample,,,,0.4545,123.1,,,
    run-001,outcome,,,,,,sheared,87.2,

* ``segment`` rows, in base -> tip order: length_mm, curvature_per_mm, spinning
  (true/false, 1/0, yes/no);
* ``sample`` rows, in depth order: depth_mm, force_mN;
* at most one ``outcome`` row: shear_status (sheared/not_sheared/unknown; default:
  sheared if shear_depth_mm is given), shear_depth_mm, final_depth_mm (optional).

Without a ``run`` column the file is one run named after the file (its stem). Columns a
file does not need may be left out; unknown columns are refused. Row numbers count the
header as row 1.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.fitting.runs import RunData, RunValidationError, ShearStatus

COLUMNS = (
    "run",
    "kind",
    "length_mm",
    "curvature_per_mm",
    "spinning",
    "depth_mm",
    "force_mN",
    "shear_status",
    "shear_depth_mm",
    "final_depth_mm",
)
_KINDS = ("segment", "sample", "outcome")
_TRUE = {"true", "1", "yes", "y", "t"}
_FALSE = {"false", "0", "no", "n", "f"}
_RUN_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
MAX_ERRORS = 100


class CsvDatasetError(ValueError):
    """All problems found, each ``{"field": "file:row:column", "message", "code"}``."""

    def __init__(self, errors: list[dict[str, str]]) -> None:
        head = errors[0] if errors else {"field": "csv", "message": "invalid"}
        super().__init__(f"{head['field']}: {head['message']}")
        self.errors = errors


@dataclass
class _RunRows:
    first_row: int
    seg_rows: list[int] = field(default_factory=list)
    lengths: list[float] = field(default_factory=list)
    curvatures: list[float] = field(default_factory=list)
    spinning: list[bool] = field(default_factory=list)
    sample_rows: list[int] = field(default_factory=list)
    depths: list[float] = field(default_factory=list)
    forces: list[float] = field(default_factory=list)
    outcome_row: int | None = None
    shear_status: str | None = None
    shear_depth: float | None = None
    final_depth: float | None = None


class _Collector:
    def __init__(self) -> None:
        self.errors: list[dict[str, str]] = []

    def add(self, fname: str, row: int | None, column: str, message: str, code: str) -> None:
        if len(self.errors) < MAX_ERRORS:
            where = f"{fname}:{row}:{column}" if row is not None else f"{fname}:{column}"
            prefix = f"row {row}, column {column}: " if row is not None else ""
            self.errors.append({"field": where, "message": prefix + message, "code": code})

    @property
    def full(self) -> bool:
        return len(self.errors) >= MAX_ERRORS


def _run_id_from_filename(fname: str) -> str:
    stem = fname.rsplit("/", 1)[-1]
    if stem.lower().endswith(".csv"):
        stem = stem[:-4]
    return stem


def _parse_float(
    c: _Collector, fname: str, row: int, column: str, text: str, *, required: bool
) -> float | None:
    text = text.strip()
    if not text:
        if required:
            c.add(fname, row, column, "a number is required here", "missing")
        return None
    try:
        value = float(text)
    except ValueError:
        c.add(fname, row, column, f"'{text[:40]}' is not a number", "float_parsing")
        return None
    if not math.isfinite(value):
        c.add(fname, row, column, "must be a finite number", "finite_number")
        return None
    return value


def parse_csv_runs(files: Sequence[tuple[str, bytes]]) -> list[RunData]:
    """Parse one or more CSV files into validated runs (all errors reported together)."""
    c = _Collector()
    runs: dict[str, _RunRows] = {}
    owner: dict[str, str] = {}
    if not files:
        raise CsvDatasetError([{"field": "files", "message": "no CSV file", "code": "missing"}])
    for fname, data in files:
        _parse_file(c, fname, data, runs, owner)
        if c.full:
            break
    out: list[RunData] = []
    if not c.errors and not runs:
        c.add(files[0][0], None, "rows", "no runs found", "missing")
    for run_id, rr in runs.items():
        if c.full:
            break
        fname = owner[run_id]
        if not rr.lengths:
            c.add(fname, rr.first_row, "kind", f"run '{run_id}' has no segment rows", "missing")
            continue
        status = rr.shear_status
        if status is None:
            status = "sheared" if rr.shear_depth is not None else "unknown"
        try:
            out.append(
                RunData(
                    run_id=run_id,
                    segment_length_mm=np.array(rr.lengths),
                    segment_curvature_per_mm=np.array(rr.curvatures),
                    segment_spinning=np.array(rr.spinning, dtype=bool),
                    force_depth_mm=np.array(rr.depths) if rr.depths else None,
                    force_mN=np.array(rr.forces) if rr.forces else None,
                    shear_status=ShearStatus(status),
                    shear_depth_mm=rr.shear_depth,
                    final_depth_mm=math.nan if rr.final_depth is None else rr.final_depth,
                )
            )
        except RunValidationError as exc:
            row, column = _locate(rr, exc)
            c.add(fname, row, column, f"run '{run_id}': {exc.message}", "invalid")
    if c.errors:
        raise CsvDatasetError(c.errors)
    return out


def _locate(rr: _RunRows, exc: RunValidationError) -> tuple[int, str]:
    """Map a domain validation error back to the CSV row and column at fault."""
    col = exc.field.rsplit(".", 1)[-1]
    if exc.field.startswith("segments"):
        rows = rr.seg_rows
    elif exc.field.startswith("force_samples"):
        rows = rr.sample_rows
    else:
        return (rr.outcome_row or rr.first_row), col
    if exc.index is not None and 0 <= exc.index < len(rows):
        return rows[exc.index], col
    return (rows[0] if rows else rr.first_row), col


def _parse_file(
    c: _Collector,
    fname: str,
    data: bytes,
    runs: dict[str, _RunRows],
    owner: dict[str, str],
) -> None:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        c.add(fname, None, "encoding", "the file is not UTF-8 text", "encoding")
        return
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        c.add(fname, None, "header", "the file is empty", "missing")
        return
    except csv.Error as exc:
        c.add(fname, 1, "header", f"unreadable CSV: {exc}", "csv")
        return
    header = [h.strip() for h in header]
    for name in header:
        if name not in COLUMNS:
            c.add(
                fname,
                1,
                name[:40] or "?",
                f"unknown column; allowed: {', '.join(COLUMNS)}",
                "unknown_column",
            )
    if len(set(header)) != len(header):
        c.add(fname, 1, "header", "a column appears twice", "duplicate")
    if "kind" not in header:
        c.add(fname, 1, "kind", "the 'kind' column is required", "missing")
    if c.errors:
        return
    index = {name: i for i, name in enumerate(header)}
    has_run = "run" in index
    default_run = _run_id_from_filename(fname)
    if not has_run and not _RUN_ID_RE.match(default_run):
        c.add(fname, None, "run", "add a 'run' column or name the file <run_id>.csv", "missing")
        return
    row = 1
    while True:
        try:
            cells = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            c.add(fname, row + 1, "row", f"unreadable CSV: {exc}", "csv")
            return
        row += 1
        if not any(cell.strip() for cell in cells):
            continue  # blank line
        if len(cells) > len(header):
            c.add(fname, row, "row", f"{len(cells)} cells for {len(header)} columns", "shape")
            continue
        cells = cells + [""] * (len(header) - len(cells))

        def get(name: str, cells: list[str] = cells) -> str:
            i = index.get(name)
            return "" if i is None else cells[i]

        run_id = get("run").strip() if has_run else default_run
        if not _RUN_ID_RE.match(run_id):
            c.add(fname, row, "run", "run IDs are 1-100 letters, digits, '.', '_', '-'", "pattern")
            continue
        if run_id in owner and owner[run_id] != fname:
            c.add(fname, row, "run", f"run '{run_id}' also appears in {owner[run_id]}", "duplicate")
            continue
        rr = runs.get(run_id)
        if rr is None:
            rr = runs[run_id] = _RunRows(first_row=row)
            owner[run_id] = fname
        kind = get("kind").strip().lower()
        if kind not in _KINDS:
            c.add(fname, row, "kind", f"must be one of {', '.join(_KINDS)}", "enum")
            continue
        _check_unused(c, fname, row, kind, index, cells)
        if kind == "segment":
            length = _parse_float(c, fname, row, "length_mm", get("length_mm"), required=True)
            curv = _parse_float(
                c, fname, row, "curvature_per_mm", get("curvature_per_mm"), required=True
            )
            spin_text = get("spinning").strip().lower()
            spin: bool | None = None
            if spin_text in _TRUE:
                spin = True
            elif spin_text in _FALSE:
                spin = False
            else:
                c.add(fname, row, "spinning", "must be true or false", "bool_parsing")
            if length is not None and curv is not None and spin is not None:
                rr.seg_rows.append(row)
                rr.lengths.append(length)
                rr.curvatures.append(curv)
                rr.spinning.append(spin)
        elif kind == "sample":
            depth = _parse_float(c, fname, row, "depth_mm", get("depth_mm"), required=True)
            force = _parse_float(c, fname, row, "force_mN", get("force_mN"), required=True)
            if depth is not None and force is not None:
                rr.sample_rows.append(row)
                rr.depths.append(depth)
                rr.forces.append(force)
        else:
            if rr.outcome_row is not None:
                c.add(
                    fname,
                    row,
                    "kind",
                    f"second outcome row (first: row {rr.outcome_row})",
                    "duplicate",
                )
                continue
            rr.outcome_row = row
            status = get("shear_status").strip().lower()
            if status and status not in {s.value for s in ShearStatus}:
                c.add(fname, row, "shear_status", "must be sheared, not_sheared or unknown", "enum")
            else:
                rr.shear_status = status or None
            rr.shear_depth = _parse_float(
                c, fname, row, "shear_depth_mm", get("shear_depth_mm"), required=False
            )
            rr.final_depth = _parse_float(
                c, fname, row, "final_depth_mm", get("final_depth_mm"), required=False
            )
        if c.full:
            return


_USED = {
    "segment": {"run", "kind", "length_mm", "curvature_per_mm", "spinning"},
    "sample": {"run", "kind", "depth_mm", "force_mN"},
    "outcome": {"run", "kind", "shear_status", "shear_depth_mm", "final_depth_mm"},
}


def _check_unused(
    c: _Collector, fname: str, row: int, kind: str, index: dict[str, int], cells: list[str]
) -> None:
    """A value in a column that this kind of row does not use is a mistake, not noise."""
    for name, i in index.items():
        if name not in _USED[kind] and cells[i].strip():
            c.add(fname, row, name, f"must be empty on a '{kind}' row", "unexpected")


def _fmt(value: float) -> str:
    return repr(float(value))


def runs_to_csv(runs: Sequence[RunData]) -> str:
    """The long-table form (with a ``run`` column) of ``runs``; parses back losslessly."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    blank = [""] * (len(COLUMNS) - 2)
    for run in runs:
        for ell, k, sp in zip(
            run.segment_length_mm, run.segment_curvature_per_mm, run.segment_spinning, strict=True
        ):
            w.writerow(
                [
                    run.run_id,
                    "segment",
                    _fmt(ell),
                    _fmt(k),
                    "true" if sp else "false",
                    "",
                    "",
                    "",
                    "",
                    "",
                ]
            )
        if run.force_depth_mm is not None and run.force_mN is not None:
            for d, f in zip(run.force_depth_mm, run.force_mN, strict=True):
                w.writerow([run.run_id, "sample", "", "", "", _fmt(d), _fmt(f), "", "", ""])
        w.writerow(
            [
                run.run_id,
                "outcome",
                *blank[:5],
                run.shear_status.value,
                "" if run.shear_depth_mm is None else _fmt(run.shear_depth_mm),
                _fmt(run.final_depth_mm),
            ]
        )
    return buf.getvalue()
