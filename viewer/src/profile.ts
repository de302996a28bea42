// Placing the force profile on the drawn polyline: arc length of the points, then f_perp(s).

import type { Profile, Segment, Vec3 } from "./types";

export function arcLengths(points: Vec3[]): number[] {
  const s = new Array<number>(points.length);
  let acc = 0;
  for (let i = 0; i < points.length; i++) {
    if (i > 0) {
      const a = points[i - 1];
      const b = points[i];
      acc += Math.hypot(b[0] - a[0], b[1] - a[1], b[2] - a[2]);
    }
    s[i] = acc;
  }
  return s;
}

/**
 * Value of a dense base->tip profile at arc length s. Segment ends appear twice in the profile
 * (f_perp jumps where curvature does); at such an s the later entry (the next segment) is used,
 * between samples values are linear.
 */
export function sampleAt(sArr: number[], vArr: number[], s: number): number {
  const n = sArr.length;
  if (n === 0) return NaN;
  if (s <= sArr[0]) return vArr[0];
  if (s >= sArr[n - 1]) return vArr[n - 1];
  let lo = 0;
  let hi = n - 1;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (sArr[mid] <= s) lo = mid;
    else hi = mid;
  }
  const ds = sArr[hi] - sArr[lo];
  if (ds <= 0) return vArr[hi];
  return vArr[lo] + ((vArr[hi] - vArr[lo]) * (s - sArr[lo])) / ds;
}

/** f_perp at every point of the polyline (null when the path has no force profile). */
export function forceAlong(points: Vec3[], profile: Profile | null): number[] | null {
  if (!profile || profile.s_mm.length === 0) return null;
  const s = arcLengths(points);
  const total = s[s.length - 1];
  const L = profile.s_mm[profile.s_mm.length - 1];
  const scale = total > 0 ? L / total : 0;
  return s.map((v) => sampleAt(profile.s_mm, profile.normal_force_mN_per_mm, v * scale));
}

export function maxOf(values: number[]): number {
  let m = -Infinity;
  for (const v of values) if (v > m) m = v;
  return m;
}

type V = [number, number, number];
const add = (a: V, b: V, k: number): V => [a[0] + b[0] * k, a[1] + b[1] * k, a[2] + b[2] * k];
const norm = (a: V): V => {
  const l = Math.hypot(a[0], a[1], a[2]) || 1;
  return [a[0] / l, a[1] / l, a[2] / l];
};

/**
 * Centreline of constant-curvature segments, ~0.5 mm spacing. With start positions, tangents
 * and bend directions (a planner Solution) the real shape; without (a bare path of lengths and
 * curvatures, which does not say where each segment bends) every arc bends toward +x in the
 * x-z plane, starting at the origin along +z.
 */
export function centreline(segments: Segment[]): { points: Vec3[]; planar: boolean } {
  const planar = !segments.every((s) => s.start_position_mm && s.start_tangent && s.bend_direction);
  const pts: Vec3[] = [];
  let p: V = [0, 0, 0];
  let t: V = [0, 0, 1];
  segments.forEach((seg, i) => {
    let bend: V = [1, 0, 0];
    if (!planar) {
      p = [...(seg.start_position_mm as V)];
      t = norm([...(seg.start_tangent as V)]);
      bend = [...(seg.bend_direction as V)];
    } else {
      // Keep "bend" perpendicular to the current tangent, in the x-z plane.
      bend = norm([t[2], 0, -t[0]]);
    }
    const k = seg.curvature_per_mm;
    const n = Math.max(1, Math.ceil(seg.length_mm / 0.5));
    for (let j = i === 0 ? 0 : 1; j <= n; j++) {
      const s = (seg.length_mm * j) / n;
      if (k > 0) {
        const a = k * s;
        const q = add(add(p, t, Math.sin(a) / k), bend, (1 - Math.cos(a)) / k);
        pts.push(q);
      } else {
        pts.push(add(p, t, s));
      }
    }
    const L = seg.length_mm;
    if (k > 0) {
      const a = k * L;
      const endP = add(add(p, t, Math.sin(a) / k), bend, (1 - Math.cos(a)) / k);
      const endT = norm(add([t[0] * Math.cos(a), t[1] * Math.cos(a), t[2] * Math.cos(a)], bend, Math.sin(a)));
      p = endP;
      t = endT;
    } else {
      p = add(p, t, L);
    }
  });
  return { points: pts as Vec3[], planar };
}
