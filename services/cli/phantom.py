"""``capstan phantom``: generate a seeded lung-biopsy phantom (meshes + two scenes).

    capstan phantom --seed N --out DIR [--detail D] [--min-radius MM] [--format stl|ply]
                    [--target-side right|left] [--time-limit S]

Writes DIR/meshes/<structure>.<fmt> (one binary file per structure), DIR/percutaneous.json
and DIR/transbronchial.json (``schemas.planning.PlanningScene``, meshes by relative path,
ready for ``capstan plan``) and DIR/phantom.json (provenance: generator arguments, triangle
counts, target, insertion candidates, SHA-256 of every file). The same arguments always
write byte-identical files.

Exit status: 0 written, 2 invalid option, 1 generation failed (message on stderr).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

EXIT_BAD_INPUT = 2
EXIT_FAILED = 1


def _fail(message: str, code: int) -> None:
    typer.echo(f"Error: {' '.join(message.split())}", err=True)
    raise typer.Exit(code)


def phantom_command(
    out: Annotated[Path, typer.Option("--out", help="output directory (created if missing)")],
    seed: Annotated[int, typer.Option("--seed", help="phantom seed (same seed, same files)")] = 0,
    detail: Annotated[
        float,
        typer.Option(
            "--detail", help="tessellation scale, same anatomy (1: ~70k triangles, 4: ~260k; 0.2-8)"
        ),
    ] = 1.0,
    min_radius: Annotated[
        float, typer.Option("--min-radius", help="smallest branch radius grown, mm (0.5-5)")
    ] = 1.0,
    mesh_format: Annotated[str, typer.Option("--format", help="stl (binary) or ply")] = "stl",
    target_side: Annotated[
        str, typer.Option("--target-side", help="lung holding the tumour: right or left")
    ] = "right",
    time_limit: Annotated[
        float, typer.Option("--time-limit", help="time_limit_s written into the scenes")
    ] = 10.0,
    quiet: Annotated[bool, typer.Option("--quiet", help="no summary")] = False,
) -> None:
    """Generate a thorax phantom with a percutaneous and a transbronchial scene."""
    if mesh_format not in ("stl", "ply"):
        _fail(f"--format must be 'stl' or 'ply', got {mesh_format!r}", EXIT_BAD_INPUT)
    if target_side not in ("right", "left"):
        _fail(f"--target-side must be 'right' or 'left', got {target_side!r}", EXIT_BAD_INPUT)
    if not 0.2 <= detail <= 8.0:
        _fail(f"--detail must lie in [0.2, 8], got {detail}", EXIT_BAD_INPUT)
    if not 0.5 <= min_radius <= 5.0:
        _fail(f"--min-radius must lie in [0.5, 5], got {min_radius}", EXIT_BAD_INPUT)
    if seed < 0:
        _fail(f"--seed must be >= 0, got {seed}", EXIT_BAD_INPUT)
    if not time_limit > 0:
        _fail(f"--time-limit must be > 0, got {time_limit}", EXIT_BAD_INPUT)

    from services.anatomy.phantom import export_phantom, generate_lung_phantom

    t0 = time.monotonic()
    try:
        phantom = generate_lung_phantom(
            seed,
            detail=detail,
            min_radius_mm=min_radius,
            target_side=target_side,  # type: ignore[arg-type]
        )
        written = export_phantom(
            phantom,
            out,
            mesh_format=mesh_format,  # type: ignore[arg-type]
            time_limit_s=time_limit,
        )
    except (RuntimeError, ValueError, OSError) as exc:
        _fail(f"phantom generation failed: {exc}", EXIT_FAILED)
        return
    if quiet:
        return
    elapsed = time.monotonic() - t0
    typer.echo(
        f"phantom seed {seed}: {phantom.triangle_count} triangles in {elapsed:.1f} s -> {out}"
    )
    for s in phantom.structures:
        typer.echo(f"  {written.mesh_files[s.name]:<24} {s.role:<9} {s.triangle_count:>7} tris")
    for tb in phantom.trees.values():
        typer.echo(
            f"  {tb.name:<9} {len(tb):>5} branches, generations <= {int(tb.generation.max())}, "
            f"radius {tb.radius_mm.min():.2f}-{tb.radius_mm.max():.2f} mm"
        )
    t = phantom.tumour
    typer.echo(
        f"  tumour r={t.radius_mm:.1f} mm in the {t.side} lung, {t.pleura_depth_mm:.1f} mm deep"
    )
    for mode, rel in written.scene_files.items():
        typer.echo(f"  scene {mode:<15} {rel}")
    missing = {"percutaneous", "transbronchial"} - set(written.scene_files)
    for mode in sorted(missing):
        typer.echo(f"  scene {mode:<15} none (no admissible insertion found)")
