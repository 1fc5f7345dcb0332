"""Division of a point cloud into blocks that each fit one polynomial surface (iMG step 3a).

The cloud's bounding box is cut into cubic-ish cells, n1 along its longest side. A cell whose
fitting error E exceeds tau_e is cut into n2^3 sub-cells, n2 = 2, 3, ... until every sub-cell
passes (or n2 reaches ``max_split``). Adjacent blocks (cells sharing part of a face, then unions
of them) are merged, best merged fit first, while the merged fit passes. Finally every cell is
enlarged about its centre so that neighbouring blocks overlap; a block's points are those inside
any of its enlarged cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from img_core.errors import InputError
from img_core.geometry.cloud import point_spacing
from img_core.geometry.surface_fits import fitting_error
from img_core.steps.fine.config import FineConfig


@dataclass(frozen=True)
class Blocks:
    """K axis-aligned blocks (already enlarged) and the cloud points inside each."""

    mins: np.ndarray
    """(K, 3) float64 lower corners."""
    maxs: np.ndarray
    """(K, 3) float64 upper corners."""
    errors: np.ndarray
    """(K,) float64 fitting error E of the points the block owns."""
    owner: np.ndarray
    """(N,) int64 the block owning each point (before enlargement; every point has one)."""
    member_ptr: np.ndarray
    """(K + 1,) int64 CSR offsets into ``member_idx``."""
    member_idx: np.ndarray
    """(M,) int64 indices of the points inside each enlarged block (M >= N, blocks overlap)."""
    cell_mins: np.ndarray
    """(C, 3) float64 lower corners of the enlarged grid cells that make up the blocks."""
    cell_maxs: np.ndarray
    """(C, 3) float64 upper corners of the cells."""
    cell_block: np.ndarray
    """(C,) int64 the block each cell belongs to; ``mins``/``maxs`` bound a block's cells."""

    @property
    def count(self) -> int:
        """Number of blocks K."""
        return len(self.mins)

    def members(self, k: int) -> np.ndarray:
        """Indices of the points inside enlarged block ``k``: (n_k,) int64."""
        return self.member_idx[self.member_ptr[k]:self.member_ptr[k + 1]]


def local_planes(points: np.ndarray, k: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Planes fitted to each point's k nearest neighbours: centres (N, 3), unit normals (N, 3).

    The centres are the neighbourhoods' means, a denoised stand-in for the points themselves.
    """
    p = np.asarray(points, np.float64)
    _, nn = cKDTree(p).query(p, k=min(k, len(p)))
    centre = p[nn].mean(axis=1)
    _, _, vt = np.linalg.svd(p[nn] - centre[:, None], full_matrices=False)
    return centre, vt[:, 2, :]


def estimate_noise(points: np.ndarray, k: int = 16) -> float:
    """Robust std of the points' distances to planes fitted to their k nearest neighbours.

    Zero for points on a smooth surface sampled densely; on a noisy cloud it tracks the noise.
    The median absolute residual is scaled by 1.4826 (normal std) so outliers do not dominate.
    """
    p = np.asarray(points, np.float64)
    k = min(k, len(p))
    if k < 4:
        return 0.0
    centre, normal = local_planes(p, k)
    return float(1.4826 * np.median(np.abs(np.einsum("nj,nj->n", p - centre, normal))))


def default_tau_e(points: np.ndarray, config: FineConfig, spacing: float | None = None) -> float:
    """tau_e for ``points``: ``config.tau_e`` if set, else spacings plus a multiple of the noise.

    ``spacing``: ``point_spacing(points)`` when the caller already has it.
    """
    if config.tau_e is not None:
        return float(config.tau_e)
    if spacing is None:
        spacing = point_spacing(points)
    return config.tau_e_spacings * spacing + config.tau_e_noise * estimate_noise(points)


def _grid(lo: np.ndarray, hi: np.ndarray, counts: np.ndarray, p: np.ndarray):
    """Cells of the box [lo, hi] cut ``counts`` times per axis holding ``p``: (cell lo, hi, ids)."""
    ext = np.maximum(hi - lo, 1e-12)
    cell = np.clip(np.floor((p - lo) / ext * counts).astype(np.int64), 0, counts - 1)
    flat = np.ravel_multi_index(cell.T, counts)
    order = np.argsort(flat, kind="stable")
    keys, starts = np.unique(flat[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    out = []
    for key, s, e in zip(keys, starts, ends):
        ijk = np.array(np.unravel_index(key, counts))
        c_lo = lo + (hi - lo) * ijk / counts
        c_hi = lo + (hi - lo) * (ijk + 1) / counts
        out.append((c_lo, c_hi, order[s:e]))
    return out


def _split(points, lo, hi, idx, tau_e, cfg):
    """Sub-blocks of a failing block: the smallest n2 whose sub-blocks all pass."""
    subs = []
    for n2 in range(2, cfg.max_split + 1):
        subs = _grid(lo, hi, np.full(3, n2), points[idx])
        subs = [(a, b, idx[s]) for a, b, s in subs]
        errs = [fitting_error(points[s], cfg.order, cfg.frame, cfg.min_fit_points)
                for _, _, s in subs]
        if max(errs) <= tau_e:
            break
    return [(a, b, s, e) for (a, b, s), e in zip(subs, errs)]


def _touching(lo: np.ndarray, hi: np.ndarray, unit: float) -> np.ndarray:
    """Pairs (P, 2), i < j, of boxes sharing part of a face (touching on one axis, overlapping
    with positive length on the other two)."""
    eps = 1e-9 * unit
    pairs = []
    for i in range(len(lo) - 1):
        olo, ohi = lo[i + 1:], hi[i + 1:]
        overlap = np.minimum(hi[i], ohi) - np.maximum(lo[i], olo)
        touch = (np.abs(overlap) <= eps) & ((np.abs(hi[i] - olo) <= eps)
                                             | (np.abs(ohi - lo[i]) <= eps))
        positive = overlap > eps
        ok = (touch.sum(axis=1) == 1) & (positive.sum(axis=1) == 2)
        for j in np.flatnonzero(ok):
            pairs.append((i, i + 1 + j))
    return np.array(pairs, np.int64).reshape(-1, 2)


def _merge(points, cells, tau_e, cfg, unit):
    """Greedy merging of adjacent blocks (unions of cells), best merged fit first.

    Returns, per merged block, (cell indices, point indices, fitting error).
    """
    lo = np.array([c[0] for c in cells])
    hi = np.array([c[1] for c in cells])
    live = {i: ([i], c[2], c[3]) for i, c in enumerate(cells)}
    nbrs: dict[int, set[int]] = {i: set() for i in live}
    for i, j in _touching(lo, hi, unit):
        nbrs[int(i)].add(int(j))
        nbrs[int(j)].add(int(i))
    next_id = len(cells)
    cache: dict[tuple[int, int], float] = {}
    while True:
        pairs = []
        for a, ns in nbrs.items():
            for b in ns:
                if a >= b:
                    continue
                if (a, b) not in cache:
                    both = np.concatenate([live[a][1], live[b][1]])
                    cache[(a, b)] = fitting_error(points[both], cfg.order, cfg.frame,
                                                  cfg.min_fit_points)
                if cache[(a, b)] <= tau_e:
                    pairs.append((cache[(a, b)], a, b))
        if not pairs:
            return list(live.values())
        used: set[int] = set()
        for err, a, b in sorted(pairs):
            if a in used or b in used:
                continue
            used.update((a, b))
            ca, ia, _ = live.pop(a)
            cb, ib, _ = live.pop(b)
            live[next_id] = (ca + cb, np.concatenate([ia, ib]), err)
            joined = (nbrs.pop(a) | nbrs.pop(b)) - {a, b}
            for n in joined:
                nbrs[n] -= {a, b}
                nbrs[n].add(next_id)
            nbrs[next_id] = joined
            next_id += 1


def divide_into_blocks(points: np.ndarray, tau_e: float,
                       config: FineConfig | None = None) -> Blocks:
    """Blocks of ``points: (N, 3)`` whose points each fit a polynomial surface within ``tau_e``."""
    cfg = config or FineConfig()
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.isfinite(p).all():
        raise InputError(f"block points must be a finite non-empty (N, 3) array, got {p.shape}")
    if not tau_e > 0:
        raise InputError(f"tau_e must be positive, got {tau_e}")
    unit = float(np.ptp(p, axis=0).max()) or 1.0
    # A small pad gives flat clouds cells of positive thickness (so that they can touch).
    lo, hi = p.min(axis=0) - 1e-6 * unit, p.max(axis=0) + 1e-6 * unit
    ext = hi - lo
    counts = np.maximum(1, np.round(ext / (unit / cfg.n1))).astype(np.int64)
    blocks = []
    for c_lo, c_hi, idx in _grid(lo, hi, counts, p):
        err = fitting_error(p[idx], cfg.order, cfg.frame, cfg.min_fit_points)
        if err <= tau_e:
            blocks.append((c_lo, c_hi, idx, err))
        else:
            blocks.extend(_split(p, c_lo, c_hi, idx, tau_e, cfg))
    merged = _merge(p, blocks, tau_e, cfg, unit)
    return _finish(p, blocks, merged, cfg.enlarge)


def _finish(p: np.ndarray, cells, merged, enlarge: float) -> Blocks:
    c_lo = np.array([c[0] for c in cells])
    c_hi = np.array([c[1] for c in cells])
    centre, half = 0.5 * (c_lo + c_hi), 0.5 * (c_hi - c_lo) * enlarge
    c_lo, c_hi = centre - half, centre + half
    cell_block = np.empty(len(cells), np.int64)
    owner = np.empty(len(p), np.int64)
    ptr, members, mins, maxs = [0], [], [], []
    for k, (cids, idx, _) in enumerate(merged):
        cell_block[cids] = k
        owner[idx] = k
        lo, hi = c_lo[cids], c_hi[cids]
        mins.append(lo.min(axis=0))
        maxs.append(hi.max(axis=0))
        cand = np.flatnonzero(np.all((p >= mins[-1]) & (p <= maxs[-1]), axis=1))
        q = p[cand]
        inside = np.any(np.all((q[:, None] >= lo[None]) & (q[:, None] <= hi[None]), axis=2),
                        axis=1)
        m = np.union1d(cand[inside], idx)
        members.append(m)
        ptr.append(ptr[-1] + len(m))
    return Blocks(np.array(mins), np.array(maxs), np.array([m[2] for m in merged], np.float64),
                  owner, np.array(ptr, np.int64), np.concatenate(members).astype(np.int64),
                  c_lo, c_hi, cell_block)
