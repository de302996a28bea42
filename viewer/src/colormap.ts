// The heat-map colour scale: dark = low f_perp, light = high (inferno, sampled at tenths, so the
// PNGs of services/plots.py, drawn with matplotlib's "inferno", read the same).

const STOPS: [number, number, number][] = [
  [0x00, 0x00, 0x04], [0x16, 0x0b, 0x39], [0x42, 0x0a, 0x68], [0x6a, 0x17, 0x6e], [0x93, 0x26, 0x67],
  [0xbc, 0x37, 0x54], [0xdd, 0x51, 0x3a], [0xf3, 0x78, 0x19], [0xfc, 0xa5, 0x0a], [0xf6, 0xd7, 0x46],
  [0xfc, 0xff, 0xa4],
];

/** sRGB in [0, 1] for t in [0, 1] (clamped). */
export function colour(t: number): [number, number, number] {
  const x = Math.min(1, Math.max(0, Number.isFinite(t) ? t : 0)) * (STOPS.length - 1);
  const i = Math.min(STOPS.length - 2, Math.floor(x));
  const f = x - i;
  const a = STOPS[i];
  const b = STOPS[i + 1];
  return [0, 1, 2].map((k) => (a[k] + (b[k] - a[k]) * f) / 255) as [number, number, number];
}

export function cssColour(t: number): string {
  const [r, g, b] = colour(t);
  return `rgb(${Math.round(r * 255)}, ${Math.round(g * 255)}, ${Math.round(b * 255)})`;
}

/** Colour of a path without a force model (length objective without friction parameters). */
export const NO_FORCE_RGB: [number, number, number] = [0.86, 0.87, 0.89];
