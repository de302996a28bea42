"""``capstan synth``: write a synthetic fitting dataset (docs/science.md, fitting) to a file.

The output is the upload format of ``POST /v1/datasets`` (JSON) or ``/v1/datasets/csv``
(CSV long table); the JSON carries the true parameters in ``provenance``. Same seed, same
bytes. Bad input exits 2 with one line on stderr.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated, Literal, NoReturn

import typer

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.csvio import runs_to_csv
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import PRESET_NAMES, get_preset

EXIT_BAD_INPUT = 2


def _fail(message: str) -> NoReturn:
    typer.echo(f"Error: {' '.join(message.split())}", err=True)
    raise typer.Exit(EXIT_BAD_INPUT)


def synth_command(
    out: Annotated[str, typer.Option("--out", "-o", help="Output file, or '-' for stdout.")] = "-",
    runs: Annotated[int, typer.Option("--runs", "-n", help="Number of runs.")] = 35,
    seed: Annotated[int, typer.Option(help="Seed of the generator.")] = 0,
    preset: Annotated[
        str, typer.Option(help=f"True parameters: one of {', '.join(PRESET_NAMES)}.")
    ] = "shear-double",
    f_shear: Annotated[
        float | None, typer.Option("--f-shear", help="f_shear (mN/mm); default: the preset's.")
    ] = None,
    noise_sd: Annotated[float, typer.Option("--noise-sd", help="Force noise SD (mN).")] = 10.0,
    label_sd: Annotated[float, typer.Option("--label-sd", help="Shear label SD (mm).")] = 0.5,
    cv: Annotated[
        float, typer.Option("--cv", help="Per-run tissue variability (coefficient of variation).")
    ] = 0.0,
    fmt: Annotated[
        Literal["json", "csv"], typer.Option("--format", help="json (with provenance) or csv.")
    ] = "json",
    name: Annotated[str | None, typer.Option(help="Dataset name.")] = None,
) -> None:
    """Simulate needle-robot runs from known parameters and write them as a dataset."""
    try:
        model = get_preset(preset)
        cfg = SynthConfig(
            n_runs=runs,
            seed=seed,
            model=model,
            f_shear_mN_per_mm=f_shear,
            force_noise_sd_mN=noise_sd,
            shear_label_sd_mm=label_sd,
            run_parameter_cv=cv,
        )
    except ValueError as exc:
        _fail(str(exc))
    data = simulate_dataset(cfg)
    if fmt == "csv":
        text = runs_to_csv(data)
    else:
        ds = DatasetIn(
            name=name or f"synthetic-{preset}-{runs}-seed{seed}",
            description="Synthetic runs (capstan synth): 165 mm nitinol needle, 5 mm/s, "
            "F_ins at 11 Hz with Gaussian noise, straight spinning 10-100 mm then duty-cycled "
            "70-95 %, 150 mm or until the predicted shear depth.",
            runs=[run_from_domain(r) for r in data],
            provenance={**cfg.provenance(), "model": dataclasses.asdict(model)},
        )
        text = json.dumps(ds.model_dump(mode="json", exclude_none=True), indent=None) + "\n"
    if out == "-":
        sys.stdout.write(text)
        return
    try:
        Path(out).write_text(text)
    except OSError as exc:
        _fail(f"cannot write {out}: {exc.strerror or exc}")
    sheared = sum(1 for r in data if r.sheared)
    typer.echo(f"wrote {len(data)} runs ({sheared} sheared) to {out}", err=True)
