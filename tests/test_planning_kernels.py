"""Compiled search kernels against brute force (numpy)."""

from __future__ import annotations

import math

import numpy as np

from services.planning import rgrrt


def _tree(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    F = np.zeros((rgrrt.N_ROWS, n))
    F[rgrrt.PX : rgrrt.PZ + 1] = rng.uniform(
        [[0.0], [0.0], [0.0]], [[100.0], [80.0], [150.0]], (3, n)
    )
    u = rng.normal(size=(3, n)) + np.array([[0.0], [0.0], [-2.0]])
    F[rgrrt.UX : rgrrt.UZ + 1] = u / np.linalg.norm(u, axis=0)
    prm = np.zeros(rgrrt.N_PRM)
    prm[rgrrt.P_WLO : rgrrt.P_WLO + 3] = (0.0, 0.0, 0.0)
    prm[rgrrt.P_WHI : rgrrt.P_WHI + 3] = (100.0, 80.0, 150.0)
    prm[rgrrt.P_CELL] = 7.0
    dims = np.ceil(np.array([100.0, 80.0, 150.0]) / 7.0).astype(np.int64)
    head = np.full(int(np.prod(dims)), -1, dtype=np.int64)
    nxt = np.full(n, -1, dtype=np.int64)
    rgrrt.grid_rebuild(F, n, prm, dims, head, nxt)
    return F, prm, dims, head, nxt


def _brute(F: np.ndarray, n: int, x: np.ndarray, kmax: float, root_free: bool) -> int:
    p = F[rgrrt.PX : rgrrt.PZ + 1, :n].T
    u = F[rgrrt.UX : rgrrt.UZ + 1, :n].T
    d = x[None, :] - p
    dist = np.linalg.norm(d, axis=1)
    cosphi = np.einsum("ij,ij->i", d, u) / dist
    k = 2.0 * np.sqrt(np.maximum(0.0, 1.0 - cosphi**2)) / dist
    ok = (cosphi > 0) & (k <= kmax * (1 + 1e-9))
    if root_free:
        ok[0] = True
    if not ok.any():
        return -1
    idx = np.flatnonzero(ok)
    return int(idx[np.argmin(dist[idx])])


def _mirror(F: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    G = np.zeros((rgrrt.MIRROR_ROWS, n), dtype=np.float32)
    rgrrt.sync_mirror(F, n, G)
    return G, np.empty(n, dtype=np.float32)


def _reachable(F: np.ndarray, j: int, x: np.ndarray, kmax: float) -> bool:
    d = x - F[rgrrt.PX : rgrrt.PZ + 1, j]
    dist = float(np.linalg.norm(d))
    cosphi = float(d @ F[rgrrt.UX : rgrrt.UZ + 1, j]) / dist
    return cosphi > 0 and 2.0 * math.sqrt(max(0.0, 1.0 - cosphi**2)) / dist <= kmax * (1 + 1e-9)


def test_mirror_is_the_float32_copy_and_the_packed_argmin_is_first_of_equals() -> None:
    F = _tree(500, 3)[0]
    G, key = _mirror(F, 500)
    np.testing.assert_array_equal(G, F[: rgrrt.MIRROR_ROWS, :500].astype(np.float32))
    key[:] = np.float32(math.inf)
    assert rgrrt._argmin_key(key, 0, 500) == -1
    key[[40, 7, 300]] = np.float32(2.5)
    key[450] = np.float32(2.75)
    assert rgrrt._argmin_key(key, 0, 500) == 7
    assert rgrrt._argmin_key(key, 8, 500) == 40
    assert rgrrt._argmin_key(key, 301, 500) == 450
    key[0] = np.float32(0.0)
    assert rgrrt._argmin_key(key, 0, 500) == 0


def test_grid_nearest_reachable_equals_brute_force() -> None:
    for n, root_free in ((800, False), (6000, False), (6000, True)):
        F, prm, dims, head, nxt = _tree(n, n)
        G, key = _mirror(F, n)
        rng = np.random.default_rng(1)
        # samples inside and (goal-ball style) slightly outside the box
        xs = rng.uniform([-10.0, -10.0, -10.0], [110.0, 90.0, 160.0], (300, 3))
        for x in xs:
            got = rgrrt.nearest_reachable(
                F, n, x[0], x[1], x[2], 0.02, root_free, prm, dims, head, nxt, key, G
            )
            want = _brute(F, n, x, 0.02, root_free)
            # the float32 linear scan grow() switches to for thin trees: a reachable node as near
            # as the exact one up to float32 rounding of the distances
            best, bestd, start = (
                (0, float(np.sum((x - F[:3, 0]) ** 2)), 1) if root_free else (-1, math.inf, 0)
            )
            linear = rgrrt._nearest_linear(
                F, G, start, n, x[0], x[1], x[2], 0.02**2, best, bestd, key
            )
            if want < 0:
                assert got == -1 and linear == -1
                continue
            dw = np.linalg.norm(F[rgrrt.PX : rgrrt.PZ + 1, want] - x)
            for node, tol in ((got, 1e-12), (linear, 1e-6)):
                assert node >= 0
                assert _reachable(F, node, x, 0.02) or (root_free and node == 0)
                dg = np.linalg.norm(F[rgrrt.PX : rgrrt.PZ + 1, node] - x)
                assert math.isclose(dg, dw, rel_tol=tol, abs_tol=tol)


def test_linear_near_set_is_the_k_nearest_reachable_within_the_radius() -> None:
    """choose-parent's candidates in small and thin trees: exactly the cap nearest nodes within
    the radius that reach q (brute force), nearest first, or all of them if the buffer holds the
    tree; the root counts when its heading is free."""
    radius, kmax, cap = 60.0, 0.02, 16
    for n, root_free in ((3000, False), (6000, True)):
        F = _tree(n, 7 + n)[0]
        G, key = _mirror(F, n)
        p = F[rgrrt.PX : rgrrt.PZ + 1, :n].T
        u = F[rgrrt.UX : rgrrt.UZ + 1, :n].T
        rng = np.random.default_rng(2)
        sizes = set()
        for q in rng.uniform([0.0, 0.0, 0.0], [100.0, 80.0, 150.0], (200, 3)):
            d = q[None, :] - p
            dist = np.linalg.norm(d, axis=1)
            cosphi = np.einsum("ij,ij->i", d, u) / dist
            k = 2.0 * np.sqrt(np.maximum(0.0, 1.0 - cosphi**2)) / dist
            ok = (cosphi > 0) & (k <= kmax) & (dist <= radius)
            if root_free:
                ok[0] = dist[0] <= radius
            idx = np.flatnonzero(ok)
            want = idx[np.argsort(dist[idx], kind="stable")][:cap]
            buf = np.empty(cap, dtype=np.int64)
            got = rgrrt._near_reachable_linear(
                F, G, n, q[0], q[1], q[2], radius, kmax, root_free, key, buf
            )
            sizes.add(min(len(want), cap))
            assert got == len(want)
            np.testing.assert_allclose(dist[buf[:got]], dist[want], rtol=1e-6)
            assert set(buf[:got].tolist()) == set(want.tolist())
            # a buffer that holds the whole tree (small trees): every such node, in index order
            every = np.empty(n, dtype=np.int64)
            got = rgrrt._near_reachable_linear(
                F, G, n, q[0], q[1], q[2], radius, kmax, root_free, key, every
            )
            assert every[:got].tolist() == idx.tolist()
            # grow() reuses the nearest-node scan's keys when the new node lands on the sample
            key = np.empty(n, dtype=np.float32)
            start = 1 if root_free else 0
            rgrrt._nearest_linear(F, G, start, n, q[0], q[1], q[2], kmax**2, -1, math.inf, key)
            if root_free:
                rgrrt._root_key(F, q[0], q[1], q[2], key)
            again = np.empty(cap, dtype=np.int64)
            assert rgrrt._collect_near(key, n, radius**2, again) == len(want)
            assert again[: len(want)].tolist() == buf[: len(want)].tolist()
        assert cap in sizes and min(sizes) < cap  # both the full and the partial list were seen


def test_prune_keeps_a_subtree_below_the_bound() -> None:
    n = 2000
    rng = np.random.default_rng(4)
    F = np.zeros((rgrrt.N_ROWS, n))
    parent = np.zeros(n, dtype=np.int64)
    parent[0] = -1
    for j in range(1, n):
        parent[j] = int(rng.integers(0, j))
        F[rgrrt.COST, j] = F[rgrrt.COST, parent[j]] + rng.uniform(0, 1)  # monotone along paths
        F[rgrrt.PLEN, j] = F[rgrrt.PLEN, parent[j]] + 1.0
        F[rgrrt.PX, j] = j  # identity tag
    cmax = 3.0
    expected = [j for j in range(n) if F[rgrrt.COST, j] <= cmax]
    kept = rgrrt.prune(F, parent, n, cmax, 1e9, np.zeros(n), False)
    assert kept == len(expected)
    tags = F[rgrrt.PX, :kept].astype(int).tolist()
    assert tags == expected
    for j in range(1, kept):
        assert 0 <= parent[j] < j
        assert F[rgrrt.COST, j] >= F[rgrrt.COST, parent[j]]
