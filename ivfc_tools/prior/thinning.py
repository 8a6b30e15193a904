"""Topology-preserving thinning of a well-composed voxel solid toward a smaller target solid.

A voxel x of a solid S is *simple* when removing it changes neither the number of components, tunnels nor
cavities. With S the union of its closed unit cubes, x is simple iff its attachment set K = dx ∩ (S \\ x) (the
faces, edges and vertices of x's boundary shared with another solid voxel) is non-empty and contractible; K is
a subcomplex of the 2-sphere dx, so that holds iff K is connected with Euler characteristic 1 (Kong, "On
topology preservation in 2-D and 3-D thinning", IJPRAI 9(5), 1995; Bertrand, "Simple points, topological
numbers and geodesic neighborhoods in cubic grids", Pattern Recognition Letters 15, 1994). A voxel is removed
only if it is simple *and* its removal leaves the set well-composed (:mod:`ivfc_tools.prior.surface`), so the
boundary surface stays a closed 2-manifold of the same genus.

Voxels of one parity class (i % 2, j % 2, k % 2) are never 26-neighbours and share no 2x2x2 block, so the
test of each depends on none of the others: a class is thinned in one vectorized step, exactly as if its
voxels were removed one by one. Deterministic.
"""
from __future__ import annotations

import numpy as np

_OFFS = np.stack(np.meshgrid((-1, 0, 1), (-1, 0, 1), (-1, 0, 1), indexing="ij"), -1).reshape(-1, 3)
"""The 27 offsets of a 3x3x3 neighbourhood; position p <-> offset _OFFS[p]; the centre is 13."""


def _pos(d) -> int:
    """Neighbourhood position of offset d (3,) in {-1, 0, 1}."""
    return int((d[0] + 1) * 9 + (d[1] + 1) * 3 + (d[2] + 1))


def _cells():
    """Neighbourhood positions touching each vertex (8), edge (12: the voxels (du, dv, du + dv) around it,
    also its critical 2x2 configuration) and face (6) of the centre cube, the vertex pairs of the edges, and
    the 2x2x2 blocks containing the centre with their opposite corner pairs."""
    signs = [(sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    vert = [[_pos((dx, dy, dz)) for dx in (0, s[0]) for dy in (0, s[1]) for dz in (0, s[2])
             if (dx, dy, dz) != (0, 0, 0)] for s in signs]
    edges, edge_verts = [], []
    for a in range(3):
        u, v = [x for x in range(3) if x != a]
        for su in (-1, 1):
            for sv in (-1, 1):
                du = np.zeros(3, int)
                dv = np.zeros(3, int)
                du[u], dv[v] = su, sv
                edges.append([_pos(du), _pos(dv), _pos(du + dv)])
                ends = [s for s in signs if s[u] == su and s[v] == sv]
                edge_verts.append([signs.index(e) for e in ends])
    faces = [_pos(d) for d in _OFFS if np.abs(d).sum() == 1]
    # 2x2x2 blocks at each vertex of the centre: the 8 voxels {0, s}^3 and the opposite corner pairs
    blocks = []
    for s in signs:
        cube = [(dx, dy, dz) for dx in (0, s[0]) for dy in (0, s[1]) for dz in (0, s[2])]
        pos = [_pos(c) for c in cube]
        far = [cube.index(tuple(s[k] - c[k] for k in range(3))) for c in cube]  # the opposite corner
        opp = {tuple(sorted((pos[i], pos[far[i]]))) for i in range(8)}
        blocks.append((pos, sorted(opp)))
    return vert, edges, np.array(edge_verts), faces, blocks


_VERT, _EDGE, _EDGE_VERTS, _FACE, _BLOCKS = _cells()


def removable(nb: np.ndarray) -> np.ndarray:
    """(m,) bool: the centre of each 3x3x3 neighbourhood ``nb`` (m, 27) bool (solid centre) is simple and its
    removal leaves every 2x2 and 2x2x2 configuration containing it non-critical."""
    nb = np.asarray(nb, dtype=bool)
    vin = np.stack([nb[:, p].any(1) for p in _VERT], 1)  # (m, 8)
    ein = np.stack([nb[:, p].any(1) for p in _EDGE], 1)  # (m, 12)
    fin = nb[:, _FACE]
    chi = vin.sum(1) - ein.sum(1) + fin.sum(1)
    # connectivity of K's 1-skeleton: min-label propagation over its edges
    big = 99
    lab = np.where(vin, np.arange(8)[None], big)
    for _ in range(7):
        for e, (a, b) in enumerate(_EDGE_VERTS):
            m = np.where(ein[:, e], np.minimum(lab[:, a], lab[:, b]), big)
            lab[:, a] = np.minimum(lab[:, a], m)
            lab[:, b] = np.minimum(lab[:, b], m)
    lmin = lab.min(1, keepdims=True)
    connected = np.all((lab == lmin) | ~vin, axis=1)
    ok = (chi == 1) & connected
    # well-composed after removal: around each edge of x, x and the diagonal voxel empty with both sides solid
    for pu, pv, pd in _EDGE:
        ok &= ~(nb[:, pu] & nb[:, pv] & ~nb[:, pd])
    after = nb.copy()
    after[:, 13] = False
    for pos, opp in _BLOCKS:
        cnt = after[:, pos].sum(1)
        for a, b in opp:
            ok &= ~((cnt == 2) & after[:, a] & after[:, b])
            ok &= ~((cnt == 6) & ~after[:, a] & ~after[:, b])
    return ok


def thin(solid: np.ndarray, keep: np.ndarray, priority: np.ndarray | None = None, max_rounds: int = 200):
    """Remove simple voxels of ``solid`` (nx, ny, nz) bool, well-composed with an empty border, that are not
    in ``keep`` (same shape), until none is left; the result contains ``solid & keep`` and has ``solid``'s
    topology. ``priority`` (same shape, float, larger = farther outside ``keep``): each round tries only the
    boundary voxels with at least the median priority, so the solid shrinks evenly toward ``keep``; once none
    of those is removable, every boundary voxel.

    Returns (thinned solid, voxels removed)."""
    s = np.asarray(solid, dtype=bool).copy()
    keep = np.asarray(keep, dtype=bool)
    strides = np.array([s.shape[1] * s.shape[2], s.shape[2], 1])
    noffs = _OFFS @ strides
    parity = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    removed = 0
    flat = s.ravel()
    for _ in range(max_rounds):
        cand = s & ~keep
        inner = cand.copy()
        for a in range(3):  # boundary voxels only: some 6-neighbour empty
            inner &= np.roll(s, 1, a) & np.roll(s, -1, a)
        cand &= ~inner
        if not cand.any():
            break
        idx = np.flatnonzero(cand)
        if priority is not None:
            pr = priority.ravel()[idx]
            idx = idx[pr >= np.quantile(pr, 0.5)] if len(idx) > 64 else idx
        ijk = np.stack(np.unravel_index(idx, s.shape), 1)
        n_round = 0
        for par in parity:
            sel = idx[np.all((ijk % 2) == par, axis=1)]
            if len(sel) == 0:
                continue
            nb = flat[sel[:, None] + noffs[None]]
            rm = sel[removable(nb)]
            flat[rm] = False
            n_round += len(rm)
        removed += n_round
        if n_round == 0 and priority is None:
            break
        if n_round == 0:
            priority = None  # nothing removable among the outermost half: try every boundary voxel
    return s, removed
