"""``capstan fit``: fit one method to a dataset file locally and print the result JSON.

No server needed: reads the JSON or CSV upload format, runs the same fit the service runs
(split, fit, tau_D on all / held-out runs, optional Fig. 9 data-size curve) and prints a
``FitResultOut`` object on stdout. Bad input exits 2 with one line on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal, NoReturn

import typer
from pydantic import ValidationError

from schemas.fitting import (
    DatasetIn,
    DatasetValidationError,
    DataSizeCurveIn,
    FitRequest,
    FitResultOut,
    dataset_to_runs,
)
from services.fitting.csvio import CsvDatasetError, parse_csv_runs
from services.fitting.fit import FitError, run_fit_job
from services.fitting.runs import RunData

EXIT_BAD_INPUT = 2
EXIT_NOT_CONVERGED = 3
MAX_INPUT_BYTES = 256 * 1024 * 1024


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> NoReturn:
    typer.echo(f"Error: {' '.join(message.split())}", err=True)
    raise typer.Exit(code)


def _load(source: str) -> list[RunData]:
    try:
        raw = sys.stdin.buffer.read() if source == "-" else Path(source).read_bytes()
    except OSError as exc:
        _fail(f"cannot read {source}: {exc.strerror or exc}")
    if len(raw) > MAX_INPUT_BYTES:
        _fail(f"{source} is larger than {MAX_INPUT_BYTES} bytes")
    is_json = raw.lstrip()[:1] in (b"{", b"[")
    if not is_json:
        try:
            return parse_csv_runs([(Path(source).name if source != "-" else "stdin.csv", raw)])
        except CsvDatasetError as exc:
            e = exc.errors[0]
            more = f" (and {len(exc.errors) - 1} more)" if len(exc.errors) > 1 else ""
            _fail(f"{e['field']}: {e['message']}{more}")
    try:
        ds = DatasetIn.model_validate_json(raw)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in err["loc"]) or "input"
        _fail(f"invalid dataset in {source}: {loc}: {err['msg']}")
    try:
        return dataset_to_runs(ds, prefix="runs")
    except DatasetValidationError as exc:
        _fail(f"invalid dataset in {source}: {exc}")


def fit_command(
    dataset: Annotated[str, typer.Argument(help="Dataset file (JSON or CSV), or '-'.")],
    method: Annotated[
        Literal["force-single", "force-double", "shear-single", "shear-double"],
        typer.Option("--method", "-m"),
    ] = "force-single",
    n_fit: Annotated[
        int | None, typer.Option("--n-fit", help="Runs to fit (rest held out); default all.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the split and permutation test.")] = 0,
    f_shear: Annotated[float, typer.Option("--f-shear", help="Fixed f_shear (shear fits).")] = 17.6,
    time_limit: Annotated[float, typer.Option("--time-limit", help="Seconds.")] = 120.0,
    curve: Annotated[
        str | None,
        typer.Option("--data-size-curve", help="Comma-separated run counts, e.g. 2,4,8,12."),
    ] = None,
    repeats: Annotated[int, typer.Option(help="Repeats per data-size point.")] = 10,
    pretty: Annotated[bool, typer.Option(help="Indent the JSON.")] = False,
) -> None:
    """Fit the friction model to a dataset; print residuals, parameters and tau_D."""
    runs = _load(dataset)
    try:
        curve_in = None
        if curve:
            sizes = [int(s) for s in curve.split(",") if s.strip()]
            curve_in = DataSizeCurveIn(sizes=sizes, repeats=repeats)
        req = FitRequest(
            dataset_id="local",
            method=method,
            parameter_set_name="local",
            n_fit_runs=n_fit,
            seed=seed,
            f_shear_mN_per_mm=f_shear,
            time_limit_s=time_limit,
            data_size_curve=curve_in,
        )
    except (ValidationError, ValueError) as exc:
        _fail(f"invalid option: {exc}".splitlines()[0])
    try:
        report = run_fit_job(runs, req.to_job_options())
    except FitError as exc:
        _fail(str(exc))
    out = FitResultOut.from_report(report)
    sys.stdout.write(out.model_dump_json(indent=2 if pretty else None) + "\n")
    if out.stopped != "converged":
        raise typer.Exit(EXIT_NOT_CONVERGED)
