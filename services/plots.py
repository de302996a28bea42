"""PNG pictures of plans and force profiles (``capstan plan --plots``, ``capstan evaluate --plot``).

The paper's force heat map as static images: needle paths coloured by the modelled normal
force f_perp (inferno: dark = low, light = high, the viewer's scale), in three orthogonal
projections with the obstacles; the force profile n(s) and f_perp(s); the best cost against
time. Matplotlib's object API on the Agg canvas only (no pyplot state, no display needed), so
it is safe in a CLI, a worker or a server thread.

Figures have fixed pixel sizes (``*_SIZE_PX``) so callers and tests can rely on them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from schemas.planning import PlanningProblem, PlanOutcome, Solution
from services.anatomy.ingest import Anatomy
from services.display import simplify_for_display
from services.forcemodel.evaluate import ForceEvaluation
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath
from services.planning.track import force_along, sample_profile

__all__ = [
    "COST_SIZE_PX",
    "DPI",
    "EVALUATION_SIZE_PX",
    "PATHS_SIZE_PX",
    "PROFILE_SIZE_PX",
    "force_along",
    "plan_plots",
    "planar_centreline",
    "plot_evaluation",
    "sample_profile",
]

DPI = 100
PATHS_SIZE_PX = (1800, 640)
PROFILE_SIZE_PX = (1000, 700)
COST_SIZE_PX = (1000, 500)
EVALUATION_SIZE_PX = (1500, 560)
CMAP = "inferno"
CMAP_MAX = 0.95
"""Top of the colour map used (its last 5% is almost white, invisible on paper)."""
PROJECTIONS = (("xy", 0, 1), ("xz", 0, 2), ("yz", 1, 2))
ROLE_COLOURS = {
    "obstacle": "#c8553d",
    "boundary": "#5b8cc9",
    "sphere": "#c8553d",
    "tissue": "#8a6fb3",
}
OUTLINE_TRIANGLES = 6000
SLAB_MARGIN_MM = 10.0
"""Anatomy drawn in a projection: within this distance of the paths across the projection."""
PLOT_FORMATS = (".png", ".svg", ".pdf")

FloatArray = npt.NDArray[np.float64]


def _figure(size_px: tuple[int, int]) -> Figure:
    # Constrained layout keeps colour bars and labels apart without changing the pixel size.
    fig = Figure(figsize=(size_px[0] / DPI, size_px[1] / DPI), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    # No bbox_inches="tight": the pixel size must stay the documented one.
    fig.savefig(path, dpi=DPI, facecolor="white")
    return path


def _cmap_values(t: FloatArray) -> FloatArray:
    from matplotlib import colormaps

    cmap = colormaps[CMAP]
    return np.asarray(cmap(np.clip(t, 0.0, 1.0) * CMAP_MAX), dtype=np.float64)


def _coloured_line(
    ax: Axes,
    xy: FloatArray,
    values: FloatArray | None,
    norm: Normalize,
    width: float,
    alpha: float,
    zorder: float,
) -> None:
    segs = np.stack([xy[:-1], xy[1:]], axis=1)
    if values is None:
        colours: FloatArray | str = "#8c939c"
    else:
        mid = 0.5 * (values[:-1] + values[1:])
        colours = _cmap_values(np.asarray(norm(mid), dtype=np.float64))
    lc = LineCollection(
        list(segs), colors=colours, linewidths=width, alpha=alpha, zorder=zorder, capstyle="round"
    )
    ax.add_collection(lc)


def _slab_outlines(
    anatomy: Anatomy | None, axis: int, lo_mm: float, hi_mm: float
) -> list[tuple[str, FloatArray]]:
    """(role, triangles (M,3,3)) of each structure whose centroids lie in a slab across the
    projection axis, simplified: a projected shadow of what is near the paths (projecting
    a whole thorax through its depth would hide everything), not exact geometry."""
    out: list[tuple[str, FloatArray]] = []
    if anatomy is None:
        return out
    for s in anatomy.structures:
        v = np.asarray(s.mesh.vertices, dtype=np.float64)
        f = np.asarray(s.mesh.faces, dtype=np.int64)
        c = v[f][:, :, axis].mean(axis=1)
        sel = f[(c >= lo_mm) & (c <= hi_mm)]
        if len(sel) == 0:
            continue
        dm = simplify_for_display(v, sel, OUTLINE_TRIANGLES)
        out.append((s.role, dm.vertices_mm[dm.faces]))
    return out


def _colourbar(fig: Figure, norm: Normalize, ax: Axes | list[Axes], shear: float | None) -> None:
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap

    base = colormaps[CMAP]
    cmap = ListedColormap(base(np.linspace(0.0, CMAP_MAX, 256)))
    cb = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, fraction=0.025, pad=0.015)
    label = "normal force f⊥ (mN/mm)"
    if shear is not None and norm.vmax is not None and 0 < shear <= norm.vmax:
        cb.ax.axhline(shear, color="#1d4ed8", linewidth=2.0)
        label += f"; blue line: f_shear {shear:.3g}"
    cb.set_label(label)


def _paths_figure(
    problem: PlanningProblem, anatomy: Anatomy | None, solutions: Sequence[Solution], path: Path
) -> Path:
    fig = _figure(PATHS_SIZE_PX)
    axes = fig.subplots(1, 3)
    values = [force_along(s) for s in solutions]
    peaks = [float(np.max(v)) for v in values if v is not None and v.size]
    vmax = max(peaks) if peaks else 0.0
    shear = problem.friction.shear_force_mN_per_mm if problem.friction else None
    # All-straight paths have no normal force: keep a meaningful scale (up to f_shear).
    norm = Normalize(vmin=0.0, vmax=vmax if vmax > 0 else (shear or 1.0))
    best = len(solutions) - 1
    near = [problem.target.position_mm, problem.insertion.position_mm]
    near += [p for sol in solutions for p in sol.points_mm]
    near_lo = np.min(np.asarray(near), axis=0) - SLAB_MARGIN_MM
    near_hi = np.max(np.asarray(near), axis=0) + SLAB_MARGIN_MM
    lo = np.asarray(problem.workspace.min_mm)
    hi = np.asarray(problem.workspace.max_mm)
    for ax, (name, i, j) in zip(axes, PROJECTIONS, strict=True):
        ax.add_patch(
            Rectangle(
                (lo[i], lo[j]),
                hi[i] - lo[i],
                hi[j] - lo[j],
                fill=False,
                linestyle="--",
                edgecolor="#9aa0a6",
                linewidth=0.8,
            )
        )
        flat = 3 - i - j  # the axis the projection flattens
        for role, tris in _slab_outlines(anatomy, flat, float(near_lo[flat]), float(near_hi[flat])):
            alpha = 0.05 if role == "obstacle" else 0.02
            ax.add_collection(
                PolyCollection(
                    list(tris[:, :, [i, j]]),
                    facecolors=ROLE_COLOURS[role],
                    edgecolors="none",
                    alpha=alpha,
                    rasterized=True,
                    zorder=1,
                )
            )
        for sph in problem.spheres:
            c = sph.center_mm
            ax.add_patch(
                Circle(
                    (c[i], c[j]),
                    sph.radius_mm,
                    facecolor=ROLE_COLOURS["sphere"],
                    alpha=0.25,
                    edgecolor=ROLE_COLOURS["sphere"],
                    linewidth=0.8,
                    zorder=2,
                )
            )
        for k, (sol, v) in enumerate(zip(solutions, values, strict=True)):
            pts = np.asarray(sol.points_mm, dtype=np.float64)
            if len(pts) < 2:
                continue
            is_best = k == best
            _coloured_line(
                ax,
                pts[:, [i, j]],
                v,
                norm,
                3.2 if is_best else 1.2,
                1.0 if is_best else 0.45,
                4 if is_best else 3,
            )
        t = problem.target.position_mm
        e = problem.insertion.position_mm
        ax.plot([t[i]], [t[j]], marker="*", markersize=12, color="#15803d", zorder=5, linestyle="")
        ax.plot([e[i]], [e[j]], marker="o", markersize=7, color="#1d4ed8", zorder=5, linestyle="")
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(f"{name[0]} (mm)")
        ax.set_ylabel(f"{name[1]} (mm)")
        title = f"{name} projection"
        if anatomy is not None:
            axis_name = "xyz"[flat]
            title += f" (anatomy with {near_lo[flat]:.0f} ≤ {axis_name} ≤ {near_hi[flat]:.0f} mm)"
        ax.set_title(title, fontsize=10)
    if peaks:
        _colourbar(fig, norm, list(axes), shear)
    if not solutions:
        title = "no solution found"
    else:
        cost = solutions[-1].cost
        force = cost.max_normal_force_mN_per_mm
        title = (
            f"{len(solutions)} solution(s), best (thick): peak f⊥ "
            + ("n/a" if force is None else f"{force:.4g} mN/mm")
            + f", length {cost.length_mm:.5g} mm"
        )
    fig.suptitle(
        f"Needle paths coloured by normal force ({problem.objective} objective) — {title}",
        fontsize=11,
    )
    return _save(fig, path)


def _profile_axes(
    ax_f: Axes,
    ax_n: Axes,
    s_mm: FloatArray,
    n_mN: FloatArray,
    f_perp: FloatArray,
    shear: float | None,
    chains: tuple[FloatArray | None, FloatArray | None] = (None, None),
) -> None:
    ax_f.plot(s_mm, f_perp, color="#c2410c", linewidth=1.6, label="f⊥(s)")
    if shear is not None:
        ax_f.axhline(
            shear,
            color="#6b7280",
            linestyle="--",
            linewidth=1.0,
            label=f"f_shear = {shear:.3g} mN/mm",
        )
    if f_perp.size:
        k = int(np.argmax(f_perp))
        ax_f.plot([s_mm[k]], [f_perp[k]], marker="o", color="#c2410c")
        ax_f.annotate(f" peak {f_perp[k]:.4g}", (s_mm[k], f_perp[k]), fontsize=8)
    ax_f.set_ylabel("normal force f⊥ (mN/mm)")
    ax_f.set_ylim(bottom=0)
    ax_f.legend(loc="upper right", fontsize=8)
    ax_n.plot(s_mm, n_mN, color="#1d4ed8", linewidth=1.6, label="n(s)")
    rot, norot = chains
    if rot is not None:
        ax_n.plot(s_mm, rot, color="#0891b2", linewidth=0.9, linestyle=":", label="rotating chain")
    if norot is not None:
        ax_n.plot(
            s_mm, norot, color="#7c3aed", linewidth=0.9, linestyle=":", label="non-rotating chain"
        )
    ax_n.set_ylabel("axial force n (mN)")
    ax_n.set_xlabel("arc length s (mm), insertion site (0) → tip")
    ax_n.set_ylim(bottom=0)
    ax_n.legend(loc="upper right", fontsize=8)
    for ax in (ax_f, ax_n):
        ax.grid(True, alpha=0.3)
        if s_mm.size:
            ax.set_xlim(0, max(float(s_mm[-1]), 1e-9))


def _no_data(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="#6b7280")
    ax.set_xticks([])
    ax.set_yticks([])


def _profile_figure(problem: PlanningProblem, solutions: Sequence[Solution], path: Path) -> Path:
    fig = _figure(PROFILE_SIZE_PX)
    ax_f, ax_n = fig.subplots(2, 1, sharex=True)
    best = solutions[-1] if solutions else None
    if best is None or best.profile is None:
        why = (
            "no solution found"
            if best is None
            else "no force model (length objective without friction)"
        )
        _no_data(ax_f, why)
        _no_data(ax_n, why)
    else:
        p = best.profile
        shear = problem.friction.shear_force_mN_per_mm if problem.friction else None
        _profile_axes(
            ax_f,
            ax_n,
            np.asarray(p.s_mm),
            np.asarray(p.n_mN),
            np.asarray(p.normal_force_mN_per_mm),
            shear,
        )
    label = f"solution {best.index}, found at {best.found_at_s:.2f} s" if best else ""
    fig.suptitle(f"Force profile of the best path {label}", fontsize=11)
    return _save(fig, path)


def _cost_figure(outcome: PlanOutcome, objective: str, path: Path) -> Path:
    fig = _figure(COST_SIZE_PX)
    ax = fig.subplots(1, 1)
    sols = outcome.solutions
    force = objective == "force"
    t = [s.found_at_s for s in sols]
    y = [(s.cost.max_normal_force_mN_per_mm if force else s.cost.length_mm) for s in sols]
    pairs = [(a, b) for a, b in zip(t, y, strict=True) if b is not None and math.isfinite(b)]
    end = max([outcome.progress.elapsed_s, *t]) if t else outcome.progress.elapsed_s
    if not pairs:
        _no_data(ax, "no solution found" if not sols else "no force model")
    else:
        xs = [a for a, _ in pairs] + [end]
        ys = [b for _, b in pairs] + [pairs[-1][1]]
        ax.step(xs, ys, where="post", color="#7c3aed", linewidth=1.6)
        ax.plot(xs[:-1], ys[:-1], marker="o", linestyle="", color="#7c3aed", markersize=4)
        ax.set_xlim(0, max(end, 1e-9))
        ax.grid(True, alpha=0.3)
        if force:
            ax.set_ylim(bottom=0)
    ax.set_xlabel("time since the search started (s)")
    ax.set_ylabel("best peak normal force (mN/mm)" if force else "best path length (mm)")
    fig.suptitle(
        f"Best {'force' if force else 'length'} cost against time — {len(sols)} improving "
        f"solution(s), {outcome.progress.iterations:,} iterations, "
        f"{outcome.progress.restarts} restarts",
        fontsize=11,
    )
    return _save(fig, path)


def plan_plots(
    outcome: PlanOutcome, problem: PlanningProblem, anatomy: Anatomy | None, out_dir: Path
) -> list[Path]:
    """Write ``paths.png`` (xy/xz/yz), ``profile.png`` (best path) and ``cost.png`` into
    ``out_dir``; returns the paths written. Solutions are in the order found (last = best)."""
    out_dir = Path(out_dir)
    return [
        _paths_figure(problem, anatomy, outcome.solutions, out_dir / "paths.png"),
        _profile_figure(problem, outcome.solutions, out_dir / "profile.png"),
        _cost_figure(outcome, problem.objective, out_dir / "cost.png"),
    ]


def planar_centreline(path: SegmentPath, spacing_mm: float = 0.5) -> tuple[FloatArray, FloatArray]:
    """(points (N,2) in the bending plane, s (N,)): a path of lengths and curvatures does not
    say where each arc bends, so every arc bends the same way, from the origin along +y."""
    p = np.zeros(2)
    heading = math.pi / 2
    pts = [p.copy()]
    ss = [0.0]
    s0 = 0.0
    for length, k in zip(path.length_mm.tolist(), path.curvature_per_mm.tolist(), strict=True):
        n = max(1, math.ceil(length / spacing_mm))
        for j in range(1, n + 1):
            s = length * j / n
            if k > 0:
                a = heading - k * s
                q = (
                    p
                    + np.array([math.sin(heading) - math.sin(a), math.cos(a) - math.cos(heading)])
                    / k
                )
            else:
                q = p + s * np.array([math.cos(heading), math.sin(heading)])
            pts.append(q)
            ss.append(s0 + s)
        p = pts[-1].copy()
        heading -= k * length
        s0 += length
    return np.asarray(pts), np.asarray(ss)


def plot_evaluation(
    path: SegmentPath, evaluation: ForceEvaluation, model: FrictionModel, out: Path
) -> Path:
    """One path: its shape coloured by f_perp (drawn in one plane), f_perp(s) and n(s)."""
    out = Path(out)
    if out.suffix.lower() not in PLOT_FORMATS:
        raise ValueError(f"--plot file must end in {', '.join(PLOT_FORMATS)}, got {out.name!r}")
    fig = _figure(EVALUATION_SIZE_PX)
    grid = fig.add_gridspec(2, 2, width_ratios=[1.0, 1.35])
    ax_shape = fig.add_subplot(grid[:, 0])
    ax_f = fig.add_subplot(grid[0, 1])
    ax_n = fig.add_subplot(grid[1, 1], sharex=ax_f)
    prof = evaluation.profile
    pts, s = planar_centreline(path)
    f_pts = sample_profile(prof.s_mm, prof.normal_force_mN_per_mm, s)
    vmax = float(np.max(prof.normal_force_mN_per_mm)) if prof.normal_force_mN_per_mm.size else 0.0
    norm = Normalize(vmin=0.0, vmax=vmax if vmax > 0 else 1.0)
    _coloured_line(ax_shape, pts, f_pts, norm, 3.5, 1.0, 3)
    ax_shape.plot([pts[0, 0]], [pts[0, 1]], marker="o", color="#1d4ed8", linestyle="", zorder=4)
    ax_shape.plot(
        [pts[-1, 0]],
        [pts[-1, 1]],
        marker="*",
        markersize=12,
        color="#15803d",
        linestyle="",
        zorder=4,
    )
    pad = 5.0
    ax_shape.set_xlim(pts[:, 0].min() - pad, pts[:, 0].max() + pad)
    ax_shape.set_ylim(pts[:, 1].min() - pad, pts[:, 1].max() + pad)
    ax_shape.set_aspect("equal", adjustable="box")
    ax_shape.set_xlabel("mm (bending plane)")
    ax_shape.set_ylabel("mm (insertion direction)")
    ax_shape.set_title("shape drawn in one plane (bend directions not given)", fontsize=9)
    ax_shape.grid(True, alpha=0.3)
    shear = model.shear_force_mN_per_mm
    _colourbar(fig, norm, ax_shape, shear)
    chains = (prof.n_rot_mN, prof.n_norot_mN) if prof.n_rot_mN is not None else (None, None)
    _profile_axes(ax_f, ax_n, prof.s_mm, prof.n_mN, prof.normal_force_mN_per_mm, shear, chains)
    fig.suptitle(
        f"Force profile ({model.kind} model): peak f⊥ {evaluation.max_normal_force_mN_per_mm:.4g} "
        f"mN/mm at s = {evaluation.argmax_s_mm:.4g} mm, insertion force "
        f"{evaluation.insertion_force_mN:.4g} mN, length {evaluation.total_length_mm:.4g} mm",
        fontsize=11,
    )
    return _save(fig, out)
