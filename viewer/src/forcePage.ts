// GET /v1/force-profiles/viewer: paste or load a path, POST it to /v1/force-profiles, and draw the
// result as the same heat map (tube coloured by f_perp) with n(s) and f_perp(s).

import { ApiError, postJson, setApiKey } from "./api";
import { lineChart } from "./chart";
import { centreline, forceAlong, maxOf } from "./profile";
import { SceneView } from "./scene3d";
import type { ForceEvaluation, Segment, Vec3 } from "./types";
import { askForKey, banner, ColourBar, fmt, h } from "./ui";

const EXAMPLE = {
  parameter_set: "default",
  path: {
    segments: [
      { length_mm: 30, curvature_per_mm: 0 },
      { length_mm: 40, curvature_per_mm: 0.02 },
      { length_mm: 20, curvature_per_mm: 0 },
      { length_mm: 30, curvature_per_mm: 0.01 },
    ],
  },
};

interface Prepared {
  body: Record<string, unknown>;
  segments: Segment[];
  points: Vec3[] | null;
}

/**
 * Accepts what a user is likely to have: a full request ({path, parameter_set|friction}), a path
 * ({segments}), a bare list of segments, or a planner Solution (its geometry is then drawn as is).
 */
export function prepareRequest(doc: unknown, fallbackParameterSet: string): Prepared {
  const obj = (Array.isArray(doc) ? { segments: doc } : doc) as Record<string, unknown> | null;
  if (!obj || typeof obj !== "object") throw new Error("expected a JSON object or a list of segments");
  const pathObj = (obj.path ?? obj) as Record<string, unknown>;
  const raw = pathObj.segments;
  if (!Array.isArray(raw) || raw.length === 0) throw new Error('no "segments" list found');
  const segments = raw as Segment[];
  const keep = ["length_mm", "curvature_per_mm", "mu", "f_c_mN_per_mm", "spinning"];
  const wire = segments.map((s) => Object.fromEntries(Object.entries(s).filter(([k, v]) => keep.includes(k) && v !== null)));
  // A Solution's segments carry planner commands: "spinning" there is a command, not a model input.
  const fromSolution = Array.isArray(obj.points_mm);
  const cleaned = fromSolution ? wire.map(({ length_mm, curvature_per_mm }) => ({ length_mm, curvature_per_mm })) : wire;
  const body: Record<string, unknown> = { path: { segments: cleaned } };
  if (obj.friction) body.friction = obj.friction;
  else body.parameter_set = typeof obj.parameter_set === "string" ? obj.parameter_set : fallbackParameterSet;
  return { body, segments, points: fromSolution ? (obj.points_mm as Vec3[]) : null };
}

export class ForcePage {
  private readonly root = document.body;
  private view!: SceneView;
  private bar = new ColourBar();
  private text = h("textarea", { spellcheck: "false", rows: "14", "aria-label": "path JSON", "data-testid": "path-input" });
  private pset = h("input", { type: "text", value: "default", "aria-label": "parameter set", size: "18" });
  private file = h("input", { type: "file", accept: ".json,application/json" });
  private run = h("button", { type: "button", "data-testid": "evaluate" }, "Evaluate");
  private summary = h("div", { class: "selinfo", "data-testid": "summary" });
  private chartF = h("div", { class: "chartbox", "data-testid": "chart-f" });
  private chartN = h("div", { class: "chartbox", "data-testid": "chart-n" });
  private viewBox = h("div", { class: "viewbox", "data-testid": "view" });
  private note = h("div", { class: "viewnote" });
  private evaluations = 0;

  start(): void {
    this.text.value = JSON.stringify(EXAMPLE, null, 2);
    const header = h("header", {}, h("h1", {}, "Capstan"), h("span", { class: "plan-id" }, "force profile of a path"));
    const form = h(
      "div",
      { class: "pathform" },
      h("p", { class: "hint" }, "A path (segments base → tip), a request {path, parameter_set | friction}, or a planner solution."),
      this.text,
      h("div", { class: "row" }, h("label", {}, "parameter set ", this.pset), this.file, this.run),
    );
    const side = h("aside", {}, form, this.summary, this.chartF, this.chartN);
    this.viewBox.append(this.bar.root, this.note);
    this.root.append(header, h("main", {}, this.viewBox, side));
    this.view = new SceneView(this.viewBox);
    this.run.addEventListener("click", () => void this.evaluate());
    this.file.addEventListener("change", () => void this.loadFile());
    this.drawCharts(null);
    this.root.dataset.ready = "1";
  }

  private async loadFile(): Promise<void> {
    const f = this.file.files?.[0];
    if (!f) return;
    this.text.value = await f.text();
    await this.evaluate();
  }

  private async evaluate(): Promise<void> {
    banner(this.root, "");
    let prepared: Prepared;
    try {
      prepared = prepareRequest(JSON.parse(this.text.value), this.pset.value.trim() || "default");
    } catch (err) {
      banner(this.root, `cannot read the path: ${(err as Error).message}`);
      return;
    }
    for (;;) {
      try {
        const ev = await postJson<ForceEvaluation>("/v1/force-profiles", prepared.body);
        this.show(ev, prepared);
        return;
      } catch (err) {
        if (err instanceof ApiError && err.needsKey) {
          setApiKey(await askForKey(this.root, err.message));
          continue;
        }
        banner(this.root, `evaluation failed: ${(err as Error).message}`);
        return;
      }
    }
  }

  private show(ev: ForceEvaluation, prepared: Prepared): void {
    const { points, planar } = prepared.points
      ? { points: prepared.points, planar: false }
      : centreline(prepared.segments);
    const values = forceAlong(points, ev.profile);
    const vmax = Math.max(ev.max_normal_force_mN_per_mm, values ? maxOf(values) : 0);
    this.view.setTube(0, points, values, 0.5, vmax);
    this.view.style(0, { emphasis: "best" });
    const lo: Vec3 = [0, 1, 2].map((k) => Math.min(...points.map((p) => p[k])) - 5) as Vec3;
    const hi: Vec3 = [0, 1, 2].map((k) => Math.max(...points.map((p) => p[k])) + 5) as Vec3;
    this.view.fit(lo, hi);
    const shear = ev.parameters.shear_force_mN_per_mm ?? null;
    this.bar.update(vmax > 0 ? vmax : null, shear);
    this.note.textContent = planar ? "drawn in one plane: a path of lengths and curvatures does not say where each arc bends" : "";
    const ps = ev.parameter_set?.ref ? ` · parameter set ${ev.parameter_set.ref}` : " · inline friction";
    this.summary.textContent =
      `peak f⊥ ${fmt(ev.max_normal_force_mN_per_mm, "mN/mm")} at s = ${fmt(ev.argmax_s_mm, "mm")} · ` +
      `insertion force ${fmt(ev.insertion_force_mN, "mN")} · length ${fmt(ev.total_length_mm, "mm", 4)} · ${ev.parameters.kind} model${ps}`;
    this.drawCharts(ev);
    this.evaluations += 1;
    this.root.dataset.evaluations = String(this.evaluations);
    this.root.dataset.peak = String(ev.max_normal_force_mN_per_mm);
  }

  private drawCharts(ev: ForceEvaluation | null): void {
    const p = ev?.profile;
    const shear = ev?.parameters.shear_force_mN_per_mm ?? null;
    lineChart(this.chartF, {
      title: "Normal force f⊥(s)",
      xLabel: "s (mm), insertion site → tip",
      yLabel: "mN/mm",
      series: p ? [{ x: p.s_mm, y: p.normal_force_mN_per_mm, colour: "#c2410c" }] : [],
      hLines: shear !== null && p ? [{ y: shear, label: `f_shear ${shear}`, colour: "#6b7280" }] : [],
      empty: "evaluate a path",
    });
    lineChart(this.chartN, {
      title: "Axial force n(s)",
      xLabel: "s (mm), insertion site → tip",
      yLabel: "mN",
      series: p ? [{ x: p.s_mm, y: p.n_mN, colour: "#1d4ed8" }] : [],
      empty: "evaluate a path",
    });
  }
}
