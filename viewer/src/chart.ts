// Small SVG line charts (axes, ticks, units): enough for n(s), f_perp(s) and cost against time.

const SVG_NS = "http://www.w3.org/2000/svg";

export interface Series {
  x: number[];
  y: number[];
  colour: string;
  label?: string;
  width?: number;
  dash?: string;
  /** Draw as a step function (value holds until the next x): best cost against time. */
  step?: boolean;
  dots?: boolean;
}

export interface ChartOptions {
  title: string;
  xLabel: string;
  yLabel: string;
  series: Series[];
  hLines?: { y: number; label: string; colour: string }[];
  xMin?: number;
  xMax?: number;
  /** Lower y limit; default min(0, data); "data" fits the data (costs that barely change). */
  yMin?: number | "data";
  empty?: string;
}

function el<K extends keyof SVGElementTagNameMap>(name: K, attrs: Record<string, string | number>): SVGElementTagNameMap[K] {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  return e;
}

/** About five round tick values covering [lo, hi]. */
export function niceTicks(lo: number, hi: number, count = 5): number[] {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) ?? 10 * mag;
  const out: number[] = [];
  for (let v = Math.ceil(lo / step - 1e-9) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

export function formatNumber(v: number): string {
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e4 || a < 1e-3) return v.toExponential(1);
  if (a >= 100) return v.toFixed(0);
  if (a >= 10) return v.toFixed(1).replace(/\.0$/, "");
  return v.toPrecision(3).replace(/\.?0+$/, "");
}

const W = 400;
const H = 190;
const M = { left: 54, right: 12, top: 24, bottom: 38 };

export function lineChart(container: HTMLElement, opts: ChartOptions): void {
  container.replaceChildren();
  const svg = el("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "aria-label": opts.title });
  container.appendChild(svg);
  const title = el("text", { x: M.left, y: 15, class: "chart-title" });
  title.textContent = opts.title;
  svg.appendChild(title);

  const xs = opts.series.flatMap((s) => s.x).filter(Number.isFinite);
  const ys = [...opts.series.flatMap((s) => s.y), ...(opts.hLines ?? []).map((h) => h.y)].filter(Number.isFinite);
  const pw = W - M.left - M.right;
  const ph = H - M.top - M.bottom;
  svg.appendChild(el("rect", { x: M.left, y: M.top, width: pw, height: ph, class: "chart-frame" }));
  if (xs.length === 0 || ys.length === 0) {
    const t = el("text", { x: M.left + pw / 2, y: M.top + ph / 2, class: "chart-empty", "text-anchor": "middle" });
    t.textContent = opts.empty ?? "no data yet";
    svg.appendChild(t);
    return;
  }
  const x0 = opts.xMin ?? Math.min(...xs);
  let x1 = opts.xMax ?? Math.max(...xs);
  if (!(x1 > x0)) x1 = x0 + 1;
  const dataLo = Math.min(...ys);
  let y1 = Math.max(...ys);
  let y0: number;
  if (opts.yMin === "data") {
    const pad = (y1 - dataLo) * 0.08 || Math.abs(y1) * 0.01 || 1;
    y0 = dataLo - pad;
    y1 += pad;
  } else {
    y0 = opts.yMin ?? Math.min(0, dataLo);
    y1 = y1 > y0 ? y1 + (y1 - y0) * 0.06 : y0 + 1;
  }
  const sx = (v: number) => M.left + ((v - x0) / (x1 - x0)) * pw;
  const sy = (v: number) => M.top + ph - ((v - y0) / (y1 - y0)) * ph;

  for (const t of niceTicks(x0, x1)) {
    svg.appendChild(el("line", { x1: sx(t), x2: sx(t), y1: M.top, y2: M.top + ph, class: "chart-grid" }));
    const lab = el("text", { x: sx(t), y: M.top + ph + 13, "text-anchor": "middle", class: "chart-tick" });
    lab.textContent = formatNumber(t);
    svg.appendChild(lab);
  }
  for (const t of niceTicks(y0, y1, 4)) {
    svg.appendChild(el("line", { x1: M.left, x2: M.left + pw, y1: sy(t), y2: sy(t), class: "chart-grid" }));
    const lab = el("text", { x: M.left - 5, y: sy(t) + 3.5, "text-anchor": "end", class: "chart-tick" });
    lab.textContent = formatNumber(t);
    svg.appendChild(lab);
  }
  const xl = el("text", { x: M.left + pw / 2, y: H - 6, "text-anchor": "middle", class: "chart-label" });
  xl.textContent = opts.xLabel;
  svg.appendChild(xl);
  const yl = el("text", {
    x: 12,
    y: M.top + ph / 2,
    "text-anchor": "middle",
    class: "chart-label",
    transform: `rotate(-90 12 ${M.top + ph / 2})`,
  });
  yl.textContent = opts.yLabel;
  svg.appendChild(yl);

  for (const h of opts.hLines ?? []) {
    svg.appendChild(el("line", { x1: M.left, x2: M.left + pw, y1: sy(h.y), y2: sy(h.y), stroke: h.colour, class: "chart-hline" }));
    const t = el("text", { x: M.left + pw - 3, y: sy(h.y) - 3, "text-anchor": "end", class: "chart-tick", fill: h.colour });
    t.textContent = h.label;
    svg.appendChild(t);
  }
  for (const s of opts.series) {
    const parts: string[] = [];
    for (let i = 0; i < s.x.length; i++) {
      if (!Number.isFinite(s.x[i]) || !Number.isFinite(s.y[i])) continue;
      const X = sx(s.x[i]).toFixed(1);
      const Y = sy(s.y[i]).toFixed(1);
      if (parts.length === 0) parts.push(`M${X},${Y}`);
      else if (s.step) parts.push(`H${X}V${Y}`);
      else parts.push(`L${X},${Y}`);
    }
    if (s.step && s.x.length && opts.xMax !== undefined) parts.push(`H${sx(opts.xMax).toFixed(1)}`);
    const path = el("path", { d: parts.join(""), fill: "none", stroke: s.colour, "stroke-width": s.width ?? 1.6, class: "chart-line" });
    if (s.dash) path.setAttribute("stroke-dasharray", s.dash);
    svg.appendChild(path);
    if (s.dots) {
      for (let i = 0; i < s.x.length; i++) {
        svg.appendChild(el("circle", { cx: sx(s.x[i]), cy: sy(s.y[i]), r: 2.4, fill: s.colour }));
      }
    }
  }
  const labelled = opts.series.filter((s) => s.label);
  labelled.forEach((s, i) => {
    const y = M.top + 12 + i * 12;
    svg.appendChild(el("line", { x1: M.left + 8, x2: M.left + 22, y1: y - 3.5, y2: y - 3.5, stroke: s.colour, "stroke-width": 2 }));
    const t = el("text", { x: M.left + 26, y, class: "chart-tick" });
    t.textContent = s.label ?? "";
    svg.appendChild(t);
  });
}
