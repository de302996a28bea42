"""``capstan evaluate``: force profile of a path JSON file under a named parameter set.

Contract (other tools call it): prints one JSON object (``ForceEvaluationOut``) on stdout
and exits 0; any bad input exits 2 with exactly one line on stderr.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import ValidationError

from schemas.forcemodel import ForceEvaluationOut, PathIn, TissuesAlongIn, tissue_table
from services.cli.errors import (
    EXIT_INTERNAL,
    InputError,
    fail,
    format_validation_error,
    reject_constant,
)
from services.forcemodel.evaluate import DEFAULT_SAMPLES_PER_MM, evaluate
from services.forcemodel.presets import PRESET_NAMES, get_preset
from services.forcemodel.tissues import evaluate_tissues

MAX_INPUT_BYTES = 64 * 1024 * 1024
_fail = fail
_reject_constant = reject_constant


def _read_json(source: str) -> Any:
    try:
        if source == "-":
            raw = sys.stdin.buffer.read(MAX_INPUT_BYTES + 1)
        else:
            with open(Path(source), "rb") as fh:
                raw = fh.read(MAX_INPUT_BYTES + 1)
    except OSError as exc:
        raise InputError(f"cannot read {source}: {exc.strerror or exc}") from None
    if len(raw) > MAX_INPUT_BYTES:
        raise InputError(f"{source} is larger than {MAX_INPUT_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{source} is not UTF-8 text") from None
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{source} is not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:
        raise InputError(f"{source} is not valid JSON: nested too deeply") from None
    return data


def load_path_json(source: str) -> PathIn:
    """Read and validate a path document from a file name, or '-' for stdin."""
    data = _read_json(source)
    try:
        return PathIn.model_validate(data)
    except ValidationError as exc:
        raise InputError(f"invalid path in {source}: {format_validation_error(exc)}") from None


def load_tissues_json(source: str) -> TissuesAlongIn:
    """Read and validate a tissue file (named tissues and intervals along the path)."""
    data = _read_json(source)
    try:
        return TissuesAlongIn.model_validate(data)
    except ValidationError as exc:
        raise InputError(f"invalid tissue file {source}: {format_validation_error(exc)}") from None


def evaluate_command(
    path_json: Annotated[
        str,
        typer.Argument(
            metavar="PATH.json",
            help='Path file {"segments": [{"length_mm": .., "curvature_per_mm": ..}, ...]} '
            "(base -> tip), or - for stdin.",
            show_default=False,
        ),
    ],
    parameter_set: Annotated[
        str,
        typer.Option(
            "--parameter-set",
            "-p",
            help=f"Friction parameter preset: {', '.join(PRESET_NAMES)}.",
        ),
    ] = "shear-double",
    kappa_max: Annotated[
        float | None,
        typer.Option(
            "--kappa-max",
            help="Needle maximum curvature (1/mm) for the double model's chain rules "
            "[default: the preset's, 0.02].",
            show_default=False,
        ),
    ] = None,
    samples_per_mm: Annotated[
        float,
        typer.Option("--samples-per-mm", help="Density of the returned profile."),
    ] = DEFAULT_SAMPLES_PER_MM,
    tissues: Annotated[
        str | None,
        typer.Option(
            "--tissues",
            metavar="TISSUES.json",
            help='Tissue file {"tissues": {name: parameters}, "intervals": [{"s_start_mm", '
            '"s_end_mm", "tissue"}]}: the preset is the default tissue, the intervals cover '
            "the path base -> tip (docs/tissues.md). --kappa-max applies to every tissue.",
            show_default=False,
        ),
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option(
            "--plot", help="Also write a picture (.png/.svg/.pdf): shape by force, n(s), f_perp(s)."
        ),
    ] = None,
) -> None:
    """Evaluate the shaft-to-tissue force model on a path; print the result as JSON."""
    try:
        model = get_preset(parameter_set)
        if kappa_max is not None:
            model = model.with_kappa_max(kappa_max)
        path = load_path_json(path_json).to_domain()
        if tissues is None:
            result = evaluate(path, model, samples_per_mm=samples_per_mm)
            out = ForceEvaluationOut.from_evaluation(result, model)
        else:
            along = load_tissues_json(tissues)
            named = along.tissues
            if kappa_max is not None:
                named = {
                    k: v.model_copy(update={"kappa_max_per_mm": kappa_max})
                    for k, v in named.items()
                }
            try:
                table = tissue_table(model, named)
            except ValueError as exc:
                raise InputError(f"{tissues}: {exc}") from None
            try:
                tev = evaluate_tissues(
                    path,
                    table,
                    [iv.to_domain() for iv in along.intervals],
                    samples_per_mm=samples_per_mm,
                )
            except ValueError as exc:
                raise InputError(f"{tissues}: intervals: {exc}") from None
            result = tev.evaluation
            out = ForceEvaluationOut.from_tissue_evaluation(tev, table, report_tissues=True)
            path = tev.split.pieces  # the profile indexes pieces; same shape as the path
        if plot is not None:
            from services.plots import plot_evaluation

            try:
                plot_evaluation(path, result, model, plot)
            except OSError as exc:
                raise InputError(f"--plot {plot}: cannot write: {exc.strerror or exc}") from None
    except (InputError, ValueError) as exc:
        _fail(str(exc))
    except Exception as exc:  # a bug, still reported as one line per the CLI contract
        _fail(f"internal error: {type(exc).__name__}: {exc}", EXIT_INTERNAL)
    sys.stdout.write(out.model_dump_json())
    sys.stdout.write("\n")
    sys.stdout.flush()
