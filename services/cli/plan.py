"""``capstan plan``: run the anytime planner on a scene file and write every improved solution.

    capstan plan SCENE.json --time-limit S --objective force|length --parameter-set NAME \
        --seed N --out RESULT.json [--markups POINTS.mrk.json ...]

SCENE.json is a ``schemas.planning.PlanningScene``: the problem statement with spheres inline
and meshes as file paths (relative to the scene file) with their role and structure name.
Command-line options override the scene's values. RESULT.json is a ``PlanOutcome``
(``{"status", "message", "solutions": [...], "progress"}``), rewritten atomically after
every solution so an interrupted run keeps what it found.

Exit status: 0 succeeded, 3 no solution within the time limit, 130 interrupted (Ctrl-C;
the file holds the solutions found, status ``cancelled``), 2 invalid input (one line on
stderr, no traceback), 1 internal error.
"""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from types import FrameType
from typing import Annotated, Any

import typer

from services.cli.errors import InputError, format_validation_error
from services.cli.errors import fail as _fail
from services.cli.errors import reject_constant as _reject_constant
from services.cli.files import write_atomic

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 1
EXIT_NO_SOLUTION = 3
EXIT_INTERRUPTED = 130
MAX_SCENE_BYTES = 64 * 1024 * 1024
MAX_MESH_BYTES = 512 * 1024 * 1024
MAX_MARKUPS_BYTES = 16 * 1024 * 1024
MAX_TRIANGLES = 2_000_000
DEFAULT_PARAMETER_SET = "shear-double"


def _read_json(path: Path, what: str, limit: int) -> Any:
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limit + 1)
    except OSError as exc:
        raise InputError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    if len(raw) > limit:
        raise InputError(f"{what} {path} is larger than {limit} bytes")
    try:
        return json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise InputError(f"{what} {path} is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{what} {path} is not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from None


def load_scene(
    scene_path: Path,
    *,
    time_limit_s: float | None,
    objective: str | None,
    parameter_set: str | None,
    seed: int | None,
    markups: list[Path] | None = None,
) -> tuple[Any, Any, list[str]]:
    """Validate the scene (with overrides) and load its meshes: (problem, anatomy, notes).

    ``markups`` (3D Slicer ``.mrk.json`` files) override the scene's target position,
    insertion point, insertion direction and entry candidates, like the other options."""
    data = _read_json(scene_path, "scene", MAX_SCENE_BYTES)
    if not isinstance(data, dict):
        raise InputError(f"scene {scene_path} must be a JSON object")
    # Only once the file is read: an unreadable scene fails without these imports' cost.
    from pydantic import ValidationError

    from schemas.forcemodel import FrictionParameters
    from schemas.planning import PlanningProblem, PlanningScene
    from services.forcemodel.presets import PRESET_NAMES, get_preset

    notes: list[str] = []
    if time_limit_s is not None:
        data["time_limit_s"] = time_limit_s
    if objective is not None:
        data["objective"] = objective
    if seed is not None:
        data["seed"] = seed
    if markups:
        data = _apply_markup_files(data, markups)
    if parameter_set is not None:
        p = Path(parameter_set)
        if parameter_set.lower() in PRESET_NAMES:
            data["friction"] = FrictionParameters.from_model(get_preset(parameter_set)).model_dump(
                mode="json"
            )
        elif p.suffix == ".json" and p.exists():
            data["friction"] = _read_json(p, "parameter set", 1 << 20)
        else:
            raise InputError(
                f"unknown parameter set {parameter_set!r}: use one of {', '.join(PRESET_NAMES)} "
                "or a FrictionParameters JSON file"
            )
    elif data.get("friction") is None and data.get("objective", "force") == "force":
        data["friction"] = FrictionParameters.from_model(
            get_preset(DEFAULT_PARAMETER_SET)
        ).model_dump(mode="json")
        notes.append(f"no friction parameters given: using preset {DEFAULT_PARAMETER_SET}")
    try:
        scene = PlanningScene.model_validate(data)
    except ValidationError as exc:
        raise InputError(
            f"invalid scene {scene_path}: {format_validation_error(exc, 'scene')}"
        ) from None
    anatomy = None
    if scene.meshes:
        from services.anatomy.ingest import Anatomy, MeshValidationError, load_mesh

        structures = []
        for i, ref in enumerate(scene.meshes):
            mesh_path = Path(ref.path)
            if not mesh_path.is_absolute():
                mesh_path = scene_path.parent / mesh_path
            try:
                with open(mesh_path, "rb") as fh:
                    raw = fh.read(MAX_MESH_BYTES + 1)
            except OSError as exc:
                raise InputError(
                    f"meshes.{i}: cannot read {mesh_path}: {exc.strerror or exc}"
                ) from None
            if len(raw) > MAX_MESH_BYTES:
                raise InputError(f"meshes.{i}: {mesh_path} is larger than {MAX_MESH_BYTES} bytes")
            try:
                structures.append(
                    load_mesh(
                        raw,
                        mesh_path.name,
                        role=ref.role,
                        structure=ref.structure,
                        max_triangles=MAX_TRIANGLES,
                        label_names=(
                            None
                            if ref.label_names is None
                            else {int(k): v for k, v in ref.label_names.items()}
                        ),
                        frame=scene.frame,
                        tissue=ref.tissue,
                    )
                )
            except MeshValidationError as exc:
                raise InputError(f"meshes.{i} ({mesh_path.name}): {exc.message}") from None
        try:
            anatomy = Anatomy.from_structures(structures)
        except MeshValidationError as exc:
            raise InputError(f"meshes: {exc.message}") from None
    from services.anatomy.frames import problem_to_lps

    problem = PlanningProblem.model_validate(scene.model_dump(exclude={"meshes"}))
    return problem_to_lps(problem, scene.frame), anatomy, notes


def _apply_markup_files(data: dict[str, Any], paths: list[Path]) -> dict[str, Any]:
    from pydantic import ValidationError

    from schemas.markups import PlanMarkups
    from services.planning.markups import MarkupsError, apply_markups, read_markups

    docs = [_read_json(p, "markups file", MAX_MARKUPS_BYTES) for p in paths]
    try:
        markups = PlanMarkups.model_validate({"documents": docs})
    except ValidationError as exc:
        names = ", ".join(str(p) for p in paths)
        raise InputError(
            f"invalid markups ({names}): {format_validation_error(exc, 'markups')}"
        ) from None
    try:
        return apply_markups(data, read_markups(markups, prefix="markups"), override=True)
    except MarkupsError as exc:
        raise InputError(f"--markups: {exc}") from None


def _fmt(v: float | None, unit: str, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}g} {unit}"


def plan_command(
    scene: Annotated[Path, typer.Argument(help="scene JSON (PlanningScene)")],
    time_limit: Annotated[
        float | None, typer.Option("--time-limit", help="seconds (overrides the scene)")
    ] = None,
    objective: Annotated[
        str | None, typer.Option("--objective", help="force or length (overrides the scene)")
    ] = None,
    parameter_set: Annotated[
        str | None,
        typer.Option(
            "--parameter-set",
            help="friction preset name (force-single, force-double, shear-single, shear-double) "
            "or a FrictionParameters JSON file",
        ),
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="random seed")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="RESULT.json")] = None,
    grid_cache: Annotated[
        Path | None,
        typer.Option(
            "--grid-cache", help="directory for prepared anatomies (reused by later runs)"
        ),
    ] = None,
    markups: Annotated[
        list[Path] | None,
        typer.Option(
            "--markups",
            help="3D Slicer .mrk.json file (repeatable): named points set the target, the "
            "insertion point and direction, the entry candidates (docs/exports.md)",
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress output")] = False,
    plots: Annotated[
        Path | None,
        typer.Option(
            "--plots", help="directory for PNGs: paths by force (xy/xz/yz), profile, cost"
        ),
    ] = None,
) -> None:
    """Plan a needle path for SCENE.json and write every improved solution to --out."""
    if objective is not None and objective not in ("force", "length"):
        _fail(f"--objective must be 'force' or 'length', got {objective!r}")
    try:
        problem, anatomy, notes = load_scene(
            scene,
            time_limit_s=time_limit,
            objective=objective,
            parameter_set=parameter_set,
            seed=seed,
            markups=markups,
        )
    except InputError as exc:
        _fail(str(exc))

    from schemas.planning import PlanOutcome, Progress, Solution
    from services.planning import warmup
    from services.planning.anytime import run_anytime
    from services.planning.problem import InvalidProblemError

    tty = sys.stderr.isatty() and not quiet
    log = (lambda msg: None) if quiet else (lambda msg: typer.echo(msg, err=True))
    for note in notes:
        log(f"note: {note}")
    t_warm = warmup()
    if t_warm > 2.0:
        log(f"compiled planner kernels in {t_warm:.1f} s (cached for next runs)")
    prepared = None
    if anatomy is not None and grid_cache is not None:
        from services.settings import get_settings
        from services.stores.prepared import LocalPreparedCache

        cache = LocalPreparedCache(grid_cache, get_settings().prepared_cache_max_bytes)
        prepared = cache.get_or_prepare(anatomy)

    solutions: list[Solution] = []
    interrupted = {"flag": False}

    def on_sigint(signum: int, frame: FrameType | None) -> None:
        interrupted["flag"] = True

    previous = signal.signal(signal.SIGINT, on_sigint)

    def write_partial(status: str) -> None:
        if out is None:
            return
        doc = {"status": status, "message": "in progress", "solutions": [
            s.model_dump(mode="json") for s in solutions
        ]}  # fmt: skip
        write_atomic(out, json.dumps(doc) + "\n")

    live: Any = None
    state: dict[str, Any] = {"progress": None}

    def render() -> Any:
        from rich.table import Table

        p: Progress | None = state["progress"]
        table = Table(title=f"capstan plan {scene.name} ({problem.objective})", expand=False)
        for col in ("elapsed", "iterations", "it/s", "restarts", "tree", "solutions",
                    "best force", "best length"):  # fmt: skip
            table.add_column(col, justify="right")
        if p is not None:
            rate = p.iterations / p.elapsed_s if p.elapsed_s > 0 else 0.0
            table.add_row(
                f"{p.elapsed_s:.1f}/{problem.time_limit_s:g} s",
                f"{p.iterations:,}",
                f"{rate:,.0f}",
                str(p.restarts),
                str(p.tree_size),
                str(p.solution_count),
                _fmt(p.best_max_normal_force_mN_per_mm, "mN/mm"),
                _fmt(p.best_length_mm, "mm", 6),
            )
        return table

    def on_solution(sol: Solution) -> None:
        solutions.append(sol)
        write_partial("running")
        msg = (
            f"solution {sol.index} at {sol.found_at_s:.3f} s: force "
            f"{_fmt(sol.cost.max_normal_force_mN_per_mm, 'mN/mm')}, length "
            f"{sol.cost.length_mm:.3f} mm, clearance {_fmt(sol.cost.min_clearance_mm, 'mm')}"
        )
        if live is not None:
            live.console.print(msg)
        else:
            log(msg)

    last_line = {"t": 0.0}

    def on_progress(p: Progress) -> None:
        state["progress"] = p
        if live is not None:
            live.update(render())
        elif not quiet and p.elapsed_s - last_line["t"] >= 1.0:
            last_line["t"] = p.elapsed_s
            log(
                f"progress {p.elapsed_s:.1f} s: {p.iterations} iterations, {p.restarts} restarts, "
                f"{p.solution_count} solutions, best force "
                f"{_fmt(p.best_max_normal_force_mN_per_mm, 'mN/mm')}, best length "
                f"{_fmt(p.best_length_mm, 'mm', 6)}"
            )

    try:
        if tty:
            from rich.console import Console
            from rich.live import Live

            live = Live(render(), console=Console(stderr=True), refresh_per_second=8)
            live.start()
        try:
            outcome: PlanOutcome = run_anytime(
                problem,
                anatomy,
                on_solution=on_solution,
                on_progress=on_progress,
                should_cancel=lambda: interrupted["flag"],
                prepared=prepared,
            )
        finally:
            if live is not None:
                live.stop()
    except InvalidProblemError as exc:
        _fail(f"invalid scene {scene}: {exc.message}")
    except KeyboardInterrupt:
        write_partial("cancelled")
        _fail("interrupted", EXIT_INTERRUPTED)
    finally:
        signal.signal(signal.SIGINT, previous)
    if out is not None:
        write_atomic(out, outcome.model_dump_json() + "\n")
    elif quiet:
        # nothing else would show the result: the outcome goes to stdout, for a pipe
        typer.echo(outcome.model_dump_json())
    if plots is not None:
        _write_plots(outcome, problem, anatomy, plots, log)
    log(f"{outcome.status}: {outcome.message}")
    if outcome.status == "cancelled":
        raise typer.Exit(EXIT_INTERRUPTED)
    if outcome.status == "no_solution":
        raise typer.Exit(EXIT_NO_SOLUTION)


def _write_plots(outcome: Any, problem: Any, anatomy: Any, plots: Path, log: Any) -> None:
    """After the result is safely written: a plotting failure must not lose the plan."""
    from services.plots import plan_plots

    try:
        for written in plan_plots(outcome, problem, anatomy, plots):
            log(f"wrote {written}")
    except OSError as exc:
        _fail(f"--plots {plots}: cannot write: {exc.strerror or exc}")


__all__ = ["load_scene", "plan_command"]
