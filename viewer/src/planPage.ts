// GET /v1/plans/{id}/viewer: the plan's scene, every solution as a force-coloured tube, the best
// highlighted, live over the plan's event stream; plots of the selected solution and of cost.

import { ApiError, followEvents, getAll, getJson, request, setApiKey, type SseEvent, type StreamState } from "./api";
import { lineChart } from "./chart";
import { structureStyle } from "./anatomyColours";
import { forceAlong, maxOf } from "./profile";
import { SceneView } from "./scene3d";
import type { PlanOut, Progress, Scene, Solution } from "./types";
import { askForKey, banner, ColourBar, fmt, h, Legend } from "./ui";

const TERMINAL = new Set(["succeeded", "no_solution", "failed", "cancelled"]);

interface Entry {
  solution: Solution;
  values: number[] | null;
  peak: number | null;
}

export class PlanPage {
  private readonly planId: string;
  private readonly root = document.body;
  private view!: SceneView;
  private bar = new ColourBar();
  private legend = new Legend();
  private entries = new Map<number, Entry>();
  private bestIndex = -1;
  private selected: number | null = null;
  private followBest = true;
  private vmax = 0;
  private scene: Scene | null = null;
  private plan: PlanOut | null = null;
  private progress: Progress | null = null;
  private status = "loading";

  private el = {
    status: h("span", { class: "badge", "data-testid": "status" }, "loading"),
    count: h("span", { "data-testid": "solution-count" }, "0"),
    best: h("span", { "data-testid": "best-cost" }, "—"),
    stream: h("span", { class: "stream", "data-testid": "stream-state" }, ""),
    elapsed: h("span", {}, ""),
    list: h("tbody"),
    selInfo: h("div", { class: "selinfo" }),
    chartN: h("div", { class: "chartbox", "data-testid": "chart-n" }),
    chartF: h("div", { class: "chartbox", "data-testid": "chart-f" }),
    chartCost: h("div", { class: "chartbox", "data-testid": "chart-cost" }),
    follow: h("input", { type: "checkbox", checked: "" }),
    viewBox: h("div", { class: "viewbox", "data-testid": "view" }),
    note: h("div", { class: "viewnote" }),
  };

  constructor(planId: string) {
    this.planId = planId;
  }

  async start(): Promise<void> {
    this.layout();
    this.view = new SceneView(this.el.viewBox);
    this.view.onPick = (i) => this.select(i, true);
    for (;;) {
      try {
        await this.load();
        break;
      } catch (err) {
        if (err instanceof ApiError && err.needsKey) {
          setApiKey(await askForKey(this.root, err.message));
          continue;
        }
        this.fail(err);
        return;
      }
    }
    this.root.dataset.ready = "1";
    if (!TERMINAL.has(this.status) || this.entries.size < (this.plan?.solution_count ?? 0)) {
      void this.follow();
    } else {
      this.streamState("closed");
    }
  }

  private layout(): void {
    this.el.follow.addEventListener("change", () => {
      this.followBest = this.el.follow.checked;
      if (this.followBest && this.bestIndex >= 0) this.select(this.bestIndex, false);
    });
    const header = h(
      "header",
      {},
      h("h1", {}, "Capstan"),
      h("span", { class: "plan-id" }, `plan ${this.planId}`),
      this.el.status,
      h("span", {}, "solutions ", this.el.count),
      h("span", {}, "best ", this.el.best),
      this.el.elapsed,
      this.el.stream,
    );
    const table = h(
      "table",
      { class: "solutions" },
      h("thead", {}, h("tr", {}, h("th", {}, "#"), h("th", {}, "found (s)"), h("th", {}, "peak f⊥ (mN/mm)"), h("th", {}, "length (mm)"), h("th", {}, "clearance (mm)"))),
      this.el.list,
    );
    const side = h(
      "aside",
      {},
      h("div", { class: "row" }, h("label", {}, this.el.follow, " follow the best solution")),
      this.el.selInfo,
      this.el.chartF,
      this.el.chartN,
      this.el.chartCost,
      h("div", { class: "tablebox" }, table),
    );
    this.el.viewBox.append(this.bar.root, this.legend.root, this.el.note);
    this.root.append(header, h("main", {}, this.el.viewBox, side));
  }

  private async load(): Promise<void> {
    const base = `/v1/plans/${encodeURIComponent(this.planId)}`;
    const [plan, scene] = await Promise.all([getJson<PlanOut>(base), getJson<Scene>(`${base}/scene`)]);
    this.plan = plan;
    this.scene = scene;
    this.progress = plan.progress;
    this.setStatus(plan.status, plan.message);
    this.drawScene(scene);
    const solutions = await getAll<Solution>(`${base}/solutions`);
    for (const s of solutions) this.add(s, false);
    this.afterChange();
    void this.loadMeshes(scene);
  }

  private drawScene(scene: Scene): void {
    const v = this.view;
    const r = Math.max(0.5, scene.needle.outer_diameter_mm);
    v.addBox(scene.workspace.min_mm, scene.workspace.max_mm);
    if (scene.spheres.length) {
      this.legend.add(`spheres (${scene.spheres.length})`, "obstacle", v.addSpheres(scene.spheres));
    }
    v.addMarker(scene.target.position_mm, 0x2fbf71, r * 1.6, "target");
    v.addMarker(scene.insertion.position_mm, 0x3b82f6, r * 1.6, "insertion");
    for (const c of scene.insertion.candidates_mm.slice(0, 500)) v.addMarker(c, 0x93c5fd, r * 0.8, "candidate");
    const notes: string[] = [];
    const dir = scene.insertion.direction;
    if (dir) {
      const span = Math.max(...scene.workspace.max_mm.map((hi, i) => hi - scene.workspace.min_mm[i]));
      v.addArrow(scene.insertion.position_mm, dir, 0.12 * span, 0x3b82f6, "insertion direction");
      notes.push(scene.insertion.max_angle_deg === 0 ? "insertion pose fixed: every path starts along the arrow" : `insertion within ${scene.insertion.max_angle_deg}° of the arrow`);
    }
    v.fit(scene.workspace.min_mm, scene.workspace.max_mm);
    if (scene.anatomy && !scene.anatomy.available) notes.push("anatomy deleted: meshes not shown");
    this.el.note.textContent = notes.join(" · ");
  }

  private async loadMeshes(scene: Scene): Promise<void> {
    if (!scene.anatomy?.available) return;
    const ws = scene.workspace;
    let loaded = 0;
    await Promise.all(
      scene.anatomy.structures.map(async (s) => {
        try {
          const resp = await request(s.mesh, { headers: { Accept: "model/stl" } });
          const simplified = resp.headers.get("X-Capstan-Simplified") === "true";
          // The surface the needle enters through (skin) and any structure enclosing the whole
          // workspace would veil the paths: start them faint; the legend changes it.
          const [a, b] = s.bounds_mm;
          const encloses = [0, 1, 2].every((k) => a[k] <= ws.min_mm[k] && b[k] >= ws.max_mm[k]);
          const faint = encloses || s.name === scene.insertion.entry_structure;
          const style = structureStyle(s.name, s.role);
          const layer = this.view.addStl(await resp.arrayBuffer(), s.role, s.name, style.colour, faint ? 0.05 : undefined);
          const note = simplified ? `${s.triangle_count.toLocaleString("en")} triangles, simplified for display` : undefined;
          this.legend.add(s.name, s.role, layer, note, style);
          loaded += 1;
        } catch (err) {
          banner(this.root, `could not load structure ${s.name}: ${(err as Error).message}`);
        }
      }),
    );
    this.root.dataset.meshes = String(loaded);
  }

  private async follow(): Promise<void> {
    try {
      await followEvents(`/v1/plans/${encodeURIComponent(this.planId)}/events`, {
        onEvent: (ev) => this.onEvent(ev),
        onState: (s, d) => this.streamState(s, d),
        isFinal: (ev) => ev.event === "status" && Boolean((JSON.parse(ev.data) as { final?: boolean }).final),
      });
    } catch (err) {
      if (err instanceof ApiError && err.needsKey) {
        setApiKey(await askForKey(this.root, err.message));
        void this.follow();
        return;
      }
      banner(this.root, `live updates stopped: ${(err as Error).message}`);
    }
  }

  private onEvent(ev: SseEvent): void {
    const data = JSON.parse(ev.data) as unknown;
    if (ev.event === "solution") {
      if (this.add(data as Solution, true)) this.afterChange();
    } else if (ev.event === "progress") {
      this.progress = data as Progress;
      this.updateHeader();
      this.drawCostChart();
    } else if (ev.event === "status") {
      const s = data as { status: string; message: string };
      this.setStatus(s.status, s.message);
    }
  }

  private streamState(s: StreamState, detail?: string): void {
    const label = { connecting: "connecting…", open: "live", reconnecting: "reconnecting…", closed: "finished", failed: "stream failed" }[s];
    this.el.stream.textContent = detail ? `${label}: ${detail}` : label;
    this.el.stream.dataset.state = s;
    this.root.dataset.stream = s;
  }

  private setStatus(status: string, message: string): void {
    this.status = status;
    this.el.status.textContent = status.replace("_", " ");
    this.el.status.title = message;
    this.el.status.dataset.status = status;
    this.root.dataset.status = status;
  }

  /** Returns true if the solution is new (events replay what the list already gave). */
  private add(s: Solution, live: boolean): boolean {
    if (this.entries.has(s.index)) return false;
    const values = forceAlong(s.points_mm, s.profile);
    const peak = s.cost.max_normal_force_mN_per_mm ?? (values ? maxOf(values) : null);
    this.entries.set(s.index, { solution: s, values, peak });
    const prevBest = this.bestIndex;
    if (s.index > this.bestIndex) this.bestIndex = s.index;
    const newMax = values ? Math.max(this.vmax, maxOf(values)) : this.vmax;
    const rescale = newMax > this.vmax;
    this.vmax = newMax;
    const radius = Math.max(0.05, (this.scene?.needle.outer_diameter_mm ?? 1) / 2);
    this.view.setTube(s.index, s.points_mm, values, radius, this.vmax);
    if (rescale) this.view.recolour(this.vmax);
    if (live) this.root.dataset.live = String(Number(this.root.dataset.live ?? "0") + 1);
    if (this.bestIndex !== prevBest && this.followBest) this.selected = this.bestIndex;
    return true;
  }

  private afterChange(): void {
    if (this.selected === null && this.bestIndex >= 0) this.selected = this.bestIndex;
    for (const i of this.entries.keys()) {
      this.view.style(i, { emphasis: i === this.bestIndex ? "best" : i === this.selected ? "selected" : "other" });
    }
    const shear = this.scene?.shear_force_mN_per_mm ?? null;
    const anyForce = [...this.entries.values()].some((e) => e.values !== null);
    // All-straight paths have zero normal force: still a force model, shown on the f_shear scale.
    this.bar.update(anyForce || !this.entries.size ? (this.vmax > 0 ? this.vmax : (shear ?? 1)) : null, shear);
    this.root.dataset.solutionCount = String(this.entries.size);
    this.root.dataset.bestIndex = String(this.bestIndex);
    this.updateHeader();
    this.drawList();
    this.drawSelected();
    this.drawCostChart();
  }

  private select(index: number, byUser: boolean): void {
    if (!this.entries.has(index)) return;
    this.selected = index;
    if (byUser && index !== this.bestIndex) {
      this.followBest = false;
      this.el.follow.checked = false;
    }
    this.afterChange();
  }

  private updateHeader(): void {
    this.el.count.textContent = String(this.entries.size);
    const best = this.entries.get(this.bestIndex);
    if (best) {
      const c = best.solution.cost;
      this.el.best.textContent =
        c.max_normal_force_mN_per_mm !== null
          ? `${fmt(c.max_normal_force_mN_per_mm, "mN/mm")} · ${fmt(c.length_mm, "mm", 4)}`
          : fmt(c.length_mm, "mm", 4);
    }
    if (this.progress) {
      const p = this.progress;
      this.el.elapsed.textContent = `${p.elapsed_s.toFixed(1)} s · ${p.iterations.toLocaleString("en")} iterations · ${p.restarts} restarts`;
    }
  }

  private drawList(): void {
    const rows = [...this.entries.values()].sort((a, b) => b.solution.index - a.solution.index);
    this.el.list.replaceChildren(
      ...rows.map((e) => {
        const s = e.solution;
        const tr = h(
          "tr",
          { "data-index": String(s.index) },
          h("td", {}, String(s.index) + (s.index === this.bestIndex ? " ★" : "")),
          h("td", {}, s.found_at_s.toFixed(2)),
          h("td", {}, fmt(e.peak, "")),
          h("td", {}, fmt(s.cost.length_mm, "", 5)),
          h("td", {}, fmt(s.cost.min_clearance_mm, "")),
        );
        if (s.index === this.selected) tr.className = "sel";
        tr.addEventListener("click", () => this.select(s.index, true));
        return tr;
      }),
    );
  }

  private drawSelected(): void {
    const e = this.selected !== null ? this.entries.get(this.selected) : undefined;
    const shear = this.scene?.shear_force_mN_per_mm ?? null;
    if (!e) {
      this.el.selInfo.textContent = this.status === "no_solution" ? "No solution was found." : "Waiting for the first solution…";
      lineChart(this.el.chartF, { title: "Normal force f⊥(s)", xLabel: "s (mm), insertion site → tip", yLabel: "mN/mm", series: [] });
      lineChart(this.el.chartN, { title: "Axial force n(s)", xLabel: "s (mm), insertion site → tip", yLabel: "mN", series: [] });
      return;
    }
    const s = e.solution;
    this.el.selInfo.textContent = `Solution ${s.index}${s.index === this.bestIndex ? " (best)" : ""}: found at ${s.found_at_s.toFixed(2)} s, iteration ${s.iteration}, ${s.segments.length} segments`;
    const p = s.profile;
    const none = "no force profile (length objective without friction parameters)";
    lineChart(this.el.chartF, {
      title: "Normal force f⊥(s)",
      xLabel: "s (mm), insertion site → tip",
      yLabel: "mN/mm",
      series: p ? [{ x: p.s_mm, y: p.normal_force_mN_per_mm, colour: "#c2410c" }] : [],
      hLines: shear !== null && p ? [{ y: shear, label: `f_shear ${shear}`, colour: "#6b7280" }] : [],
      empty: none,
    });
    lineChart(this.el.chartN, {
      title: "Axial force n(s)",
      xLabel: "s (mm), insertion site → tip",
      yLabel: "mN",
      series: p ? [{ x: p.s_mm, y: p.n_mN, colour: "#1d4ed8" }] : [],
      empty: none,
    });
  }

  private drawCostChart(): void {
    const rows = [...this.entries.values()].sort((a, b) => a.solution.index - b.solution.index);
    const force = (this.scene?.objective ?? this.plan?.objective) === "force";
    const x = rows.map((e) => e.solution.found_at_s);
    const y = rows.map((e) => (force ? e.peak ?? NaN : e.solution.cost.length_mm));
    const end = Math.max(this.progress?.elapsed_s ?? 0, x.length ? x[x.length - 1] : 0);
    lineChart(this.el.chartCost, {
      title: force ? "Best peak f⊥ against time" : "Best length against time",
      xLabel: "time since the job started (s)",
      yLabel: force ? "mN/mm" : "mm",
      series: [{ x, y, colour: "#7c3aed", step: true, dots: true }],
      xMin: 0,
      xMax: end > 0 ? end : undefined,
      yMin: force ? 0 : "data",
    });
  }

  private fail(err: unknown): void {
    this.root.dataset.ready = "error";
    banner(this.root, err instanceof Error ? err.message : String(err));
  }
}
