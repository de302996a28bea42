// Tiny DOM helpers and the shared page pieces (header, colour bar, key form, messages).

import { formatNumber, niceTicks } from "./chart";
import { hexColour, type StructureStyle } from "./anatomyColours";
import { cssColour } from "./colormap";
import type { Layer } from "./scene3d";

export function h<K extends keyof HTMLElementTagNameMap>(
  tag: K,
  attrs: Record<string, string> = {},
  ...children: (Node | string | null)[]
): HTMLElementTagNameMap[K] {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else e.setAttribute(k, v);
  }
  for (const c of children) if (c !== null) e.append(c);
  return e;
}

export function fmt(v: number | null | undefined, unit: string, digits = 3): string {
  if (v === null || v === undefined || !Number.isFinite(v)) return "—";
  return `${Number(v.toPrecision(digits))} ${unit}`;
}

/** Vertical colour bar for f_perp in mN/mm, 0 at the bottom; optional f_shear tick. */
export class ColourBar {
  readonly root: HTMLElement;
  private ramp = h("div", { class: "cbar-ramp" });
  private ticks = h("div", { class: "cbar-ticks" });
  constructor() {
    const stops = Array.from({ length: 11 }, (_, i) => `${cssColour(i / 10)} ${i * 10}%`);
    this.ramp.style.background = `linear-gradient(to top, ${stops.join(", ")})`;
    this.root = h(
      "div",
      { class: "cbar", "data-testid": "colour-bar" },
      h("div", { class: "cbar-title" }, "f⊥ (mN/mm)"),
      h("div", { class: "cbar-body" }, this.ramp, this.ticks),
    );
  }

  update(vmax: number | null, shear: number | null): void {
    this.ticks.replaceChildren();
    this.root.classList.toggle("cbar-none", vmax === null);
    if (vmax === null || !(vmax > 0)) {
      this.ticks.append(h("span", { class: "cbar-note" }, "no force model"));
      return;
    }
    this.root.dataset.vmax = String(vmax);
    for (const t of niceTicks(0, vmax, 5)) {
      const tick = h("span", { class: "cbar-tick" }, formatNumber(t));
      tick.style.bottom = `${(t / vmax) * 100}%`;
      this.ticks.append(tick);
    }
    if (shear !== null && shear > 0 && shear <= vmax) {
      const s = h("span", { class: "cbar-tick cbar-shear", title: "mean shear force of the parameter set" }, `f_shear ${formatNumber(shear)}`);
      s.style.bottom = `${(shear / vmax) * 100}%`;
      this.ticks.append(s);
    }
  }
}

export function banner(root: HTMLElement, text: string, kind: "error" | "info" = "error"): void {
  let b = root.querySelector<HTMLElement>(".banner");
  if (!b) {
    b = h("div", { class: "banner", role: "alert" });
    root.prepend(b);
  }
  b.className = `banner banner-${kind}`;
  b.textContent = text;
  b.hidden = !text;
}

/** Ask for an API key (the server answered 401); resolves once one is entered. */
export function askForKey(root: HTMLElement, reason: string): Promise<string> {
  return new Promise((resolve) => {
    const input = h("input", { type: "password", autocomplete: "off", placeholder: "cap_...", "aria-label": "API key" });
    const form = h(
      "form",
      { class: "keyform" },
      h("p", {}, reason),
      h("label", {}, "API key ", input),
      h("button", { type: "submit" }, "Use key"),
      h("p", { class: "hint" }, "Kept in this tab only. You can also open the page as …/viewer#key=YOUR_KEY."),
    );
    const overlay = h("div", { class: "overlay" }, form);
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      if (!input.value.trim()) return;
      overlay.remove();
      resolve(input.value.trim());
    });
    root.append(overlay);
    input.focus();
  });
}

const ROLE_SWATCH = { obstacle: "#c8553d", boundary: "#5b8cc9" } as const;

/** Structures in the 3D view: show/hide and opacity per structure. */
export class Legend {
  private list = h("div", { class: "legend-items" });
  readonly root: HTMLElement = h("details", { class: "legend", open: "" }, h("summary", {}, "anatomy"), this.list);
  private count = 0;

  constructor() {
    this.root.hidden = true;
  }

  add(name: string, role: "obstacle" | "boundary", layer: Layer, note?: string, style?: StructureStyle): void {
    this.root.hidden = false;
    this.count += 1;
    const id = `layer-${this.count}`;
    const box = h("input", { type: "checkbox", id, checked: "" });
    const slider = h("input", { type: "range", min: "0", max: "1", step: "0.02", value: String(layer.opacity), "aria-label": `${name} opacity` });
    const swatch = h("span", { class: "swatch" });
    swatch.style.background = style ? hexColour(style.colour) : ROLE_SWATCH[role];
    const kind = style && style.kind !== role ? `${style.kind}, ` : "";
    box.addEventListener("change", () => layer.setVisible(box.checked));
    slider.addEventListener("input", () => layer.setOpacity(Number(slider.value)));
    const label = h("label", { for: id, title: `${kind}${role}${note ? `; ${note}` : ""}` }, swatch, name);
    this.list.append(h("div", { class: "legend-row", "data-structure": name, "data-kind": style?.kind ?? role }, box, label, slider));
  }
}
