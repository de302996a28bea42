"""A closed surface exported as one labelled binary STL: an airway tube ending in a vessel.

One closed tube along z (rings every ``ring_step_mm``, fan caps) whose triangles below
``SPLIT_Z`` carry attribute word 2 ("airways") and above it word 1 ("vessels"): each label's
piece alone is open (they meet at the ring at ``SPLIT_Z``), their union is closed. Written
with numpy record by record, independent of the ingest code and of trimesh's exporters.
"""

from __future__ import annotations

import itertools

import numpy as np

RADIUS_MM = 5.0
Z0_MM = 20.0
Z1_MM = 80.0
SPLIT_Z_MM = 50.0
SECTIONS = 48
VESSEL, AIRWAY = 1, 2
LABEL_NAMES = {VESSEL: "vessels", AIRWAY: "airways"}

_RECORD = np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])


def tube_triangles(ring_step_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 3) outward-wound triangles and their attribute words."""
    zs = np.arange(Z0_MM, Z1_MM + 1e-9, ring_step_mm)
    assert np.any(np.isclose(zs, SPLIT_Z_MM)), "the split must fall on a ring"
    th = 2 * np.pi * np.arange(SECTIONS) / SECTIONS
    ring = np.stack([RADIUS_MM * np.cos(th), RADIUS_MM * np.sin(th)], axis=1)
    tris: list[np.ndarray] = []
    for za, zb in itertools.pairwise(zs):
        for k in range(SECTIONS):
            k1 = (k + 1) % SECTIONS
            a = np.array([*ring[k], za])
            b = np.array([*ring[k1], za])
            c = np.array([*ring[k1], zb])
            d = np.array([*ring[k], zb])
            tris += [np.array([a, b, c]), np.array([a, c, d])]
    for z, up in ((zs[0], False), (zs[-1], True)):
        centre = np.array([0.0, 0.0, z])
        for k in range(SECTIONS):
            k1 = (k + 1) % SECTIONS
            p, q = np.array([*ring[k], z]), np.array([*ring[k1], z])
            tris.append(np.array([centre, p, q]) if up else np.array([centre, q, p]))
    out = np.array(tris)
    centroid_z = out[:, :, 2].mean(axis=1)
    attrs = np.where(centroid_z < SPLIT_Z_MM, AIRWAY, VESSEL).astype(np.uint16)
    return out, attrs


def binary_stl(tris: np.ndarray, attrs: np.ndarray) -> bytes:
    rec = np.zeros(len(tris), dtype=_RECORD)
    rec["v"] = tris
    rec["a"] = attrs
    return b"labelled tube".ljust(80) + np.uint32(len(tris)).tobytes() + rec.tobytes()


def point_triangle_distances(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the nearest triangle (brute force, numpy).

    Minimum over the triangle's interior (projection when it falls inside) and its three
    edges (clamped projection onto each segment).
    """
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1)[:, None]
    best = np.full(len(points), np.inf)
    for i, p in enumerate(points):
        d_plane = np.einsum("ij,ij->i", p - a, n)
        q = p - d_plane[:, None] * n
        inside = np.ones(len(tris), dtype=bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= 0
        d = np.where(inside, np.abs(d_plane), np.inf)
        for u, v in ((a, b), (b, c), (c, a)):
            e = v - u
            t = np.clip(np.einsum("ij,ij->i", p - u, e) / np.einsum("ij,ij->i", e, e), 0, 1)
            d = np.minimum(d, np.linalg.norm(p - (u + t[:, None] * e), axis=1))
        best[i] = d.min()
    return best
