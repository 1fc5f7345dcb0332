"""The fine step's training sets: per local mesh its inputs and targets (:func:`prepare`),
grouped into padded batches of similar size for the batched MLPs and Sinkhorn, and the
checks and fused targets computed from the networks' outputs."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from img_core.geometry.sampling import lloyd_samples
from img_core.geometry.surface_fits import (
    fit_surface,
    sample_surface,
)
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.finish import quadric_targets
from img_core.steps.fine.fusion import fuse_top_k
from img_core.steps.fine.local_meshes import LocalMeshes, local_faces
from img_core.training.mlp import BatchedMLP, FixedTargets, pad_sets
from img_core.transport.sinkhorn import SinkhornConfig, match_batched

log = logging.getLogger(__name__)


_SINKHORN_ENTRIES = 4_000_000
"""Padded cost-matrix entries (problems x N x M) solved in one batched Sinkhorn call."""


@dataclass(frozen=True)
class LocalTraining:
    """One local mesh's training data in its local frame (unit radius)."""

    centre: np.ndarray  # (3,)
    scale: float  # local = (world - centre) * scale
    vertices: np.ndarray  # (n, 3) F_j's vertices (local)
    train_vertices: np.ndarray  # (n', 3) the vertices used by the alpha term, n' <= n
    samples: np.ndarray  # (m, 3) S_j (local)
    sample_point: np.ndarray  # (m,) int64 index into Phi_j of each sample's match
    held_out: np.ndarray  # (m,) bool pairs kept out of training to check the result
    surface: np.ndarray  # (n', 3) matched polynomial-surface target of each train vertex


def prepare(points: np.ndarray, lm: LocalMeshes, r2: np.ndarray, faces: np.ndarray,
             cfg: FineConfig, sinkhorn: SinkhornConfig | None,
             rng: np.random.Generator, skip_faces: np.ndarray | None = None,
             fixed: np.ndarray | None = None) -> list[LocalTraining]:
    """Local frames, Lloyd samples, the vertices' surface targets and the fixed matches.

    ``skip_faces`` (F,) bool: triangles to draw no samples from (filled holes); ``fixed`` (V,)
    bool: vertices whose surface target is their own R2 position."""
    frames, samples, clouds, verts, train, surfs = [], [], [], [], [], []
    local_targets = None
    if cfg.surface_targets == "local":
        local_targets = quadric_targets(points, r2, cfg)
        if fixed is not None:
            local_targets[fixed] = r2[fixed]
    sample_faces = faces if skip_faces is None else faces[~skip_faces]
    for j in range(lm.count):
        p = points[lm.points(j)]
        v = r2[lm.vertices(j)]
        centre = p.mean(axis=0)
        scale = 1.0 / max(float(np.linalg.norm(p - centre, axis=1).max()), 1e-12)
        pl, vl = (p - centre) * scale, (v - centre) * scale
        lf = local_faces(sample_faces, lm.vertices(j)) if len(sample_faces) else sample_faces
        if not len(lf):
            lf = local_faces(faces, lm.vertices(j))
        if len(lf):
            s = lloyd_samples(vl, lf, len(pl), rng)
        else:  # a scattered leftover set: jittered copies of its vertices
            s = vl[rng.integers(0, len(vl), len(pl))] + rng.normal(0, 1e-3, (len(pl), 3))
        frames.append((centre, scale))
        samples.append(s)
        clouds.append(pl)
        verts.append(vl)
        n_train = min(len(vl), int(np.ceil(cfg.vertex_rows * len(pl))))
        sel = np.sort(rng.choice(len(vl), n_train, replace=False))
        train.append(vl[sel])
        if local_targets is not None:
            surfs.append((local_targets[lm.vertices(j)[sel]] - centre) * scale)
        else:
            surfs.append(sample_surface(fit_surface(pl, cfg.order, cfg.frame), pl, n_train, rng))
    n = lm.count
    if local_targets is not None:  # each vertex has its own target: no matching
        idx = match_grouped(samples, clouds, sinkhorn)
        idx += [np.arange(len(t)) for t in train]
    else:
        idx = match_grouped(samples + train, clouds + surfs, sinkhorn)
    out = []
    for j in range(n):
        m = len(samples[j])
        held = np.zeros(m, bool)
        n_held = round(cfg.holdout * m) if m >= 10 else 0
        held[rng.choice(m, n_held, replace=False)] = True
        out.append(LocalTraining(frames[j][0], frames[j][1], verts[j], train[j], samples[j], idx[j],
                          held, surfs[j][idx[n + j]]))
    return out


def match_grouped(xs: list[np.ndarray], ys: list[np.ndarray],
                   config: SinkhornConfig | None) -> list[np.ndarray]:
    """Sinkhorn matches of each ``xs[i]`` into ``ys[i]``, batched by similar size.

    The default config takes the plan's row argmax (as the authors' code does) without the
    one-to-one fix-up, which is slow on many small padded problems.
    """
    cfg = config or SinkhornConfig(one_to_one=False)
    sizes = np.array([max(len(x), len(y)) for x, y in zip(xs, ys)])
    out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(xs)
    for g in chunks(sizes**2, _SINKHORN_ENTRIES, max_ratio=2.0):
        got = match_batched([torch.as_tensor(xs[i], dtype=torch.float32) for i in g],
                            [torch.as_tensor(ys[i], dtype=torch.float32) for i in g], cfg)
        for i, idx in zip(g, got):
            out[i] = idx.numpy().astype(np.int64)
    return out


def chunks(sizes: np.ndarray, max_rows: int, max_ratio: float = 1.25,
            max_items: int | None = None) -> list[np.ndarray]:
    """Indices grouped by similar size: B * (largest size) <= ``max_rows``, B <= ``max_items``
    and the largest size at most ``max_ratio`` times the smallest, so padding wastes little."""
    order = np.argsort(sizes, kind="stable")
    groups: list[np.ndarray] = []
    cur: list[int] = []
    for j in order:
        size = max(int(sizes[j]), 1)
        if cur and ((len(cur) + 1) * size > max_rows
                    or (max_items is not None and len(cur) >= max_items)
                    or size > max_ratio * max(int(sizes[cur[0]]), 1)):
            groups.append(np.array(cur))
            cur = []
        cur.append(int(j))
    if cur:
        groups.append(np.array(cur))
    return groups


def batch(locs: list[LocalTraining], targets: list[np.ndarray], alpha: float, beta: float,
           gain: float | None, device: torch.device) -> FixedTargets:
    """Padded (input, target, weight) rows: samples -> targets, then (alpha > 0) vertices ->
    surface samples; weights 1/m and alpha/n give the two means of loss L3."""
    ins, outs, ws = [], [], []
    for loc, t in zip(locs, targets):
        n = len(loc.train_vertices) if alpha > 0 else 0
        x = np.concatenate([loc.samples, loc.train_vertices[:n]])
        y = np.concatenate([t, loc.surface[:n]])
        if gain is not None:  # residual mode: the network predicts (y - x) / gain
            y = (y - x) / gain
        fit = ~loc.held_out
        w = np.concatenate([fit / max(int(fit.sum()), 1), np.full(n, alpha / max(n, 1))])
        ins.append(torch.as_tensor(beta * x, dtype=torch.float32))
        outs.append(torch.as_tensor(y, dtype=torch.float32))
        ws.append(torch.as_tensor(w, dtype=torch.float32)[:, None])
    x_in, _ = pad_sets(ins)
    y_out, _ = pad_sets(outs)
    w_pad, _ = pad_sets(ws)
    return FixedTargets(x_in.to(device), y_out.to(device), w_pad[..., 0].to(device))


def outputs(model: BatchedMLP, locs: list[LocalTraining], beta: float, gain: float | None,
             device: torch.device) -> list[tuple[np.ndarray, np.ndarray]]:
    """World-frame outputs at each local mesh's samples and vertices."""
    xs = [torch.as_tensor(beta * np.concatenate([c.samples, c.vertices]), dtype=torch.float32)
          for c in locs]
    x, _ = pad_sets(xs)
    with torch.no_grad():
        y = model(x.to(device)).double().cpu().numpy()
    res = []
    for b, c in enumerate(locs):
        m, n = len(c.samples), len(c.vertices)
        out = y[b, : m + n]
        if gain is not None:
            out = gain * out + np.concatenate([c.samples, c.vertices])
        world = out / c.scale + c.centre
        res.append((world[:m], world[m:]))
    return res


def cloud_targets(points: np.ndarray, lm: LocalMeshes, j: int, loc: LocalTraining) -> np.ndarray:
    """Pass-1 targets of local mesh ``j``: the matched points of Phi_j, local frame (m_j, 3)."""
    return (points[lm.points(j)][loc.sample_point] - loc.centre) * loc.scale


def improves(points: np.ndarray, normals: np.ndarray, lm: LocalMeshes, j: int, loc: LocalTraining,
              at_samples: np.ndarray) -> bool:
    """Whether local mesh ``j``'s network brought its held-out samples closer to their points.

    The distance is measured along each matched point's normal: the tangential offset of a
    matched pair is sampling noise (about a point spacing), the normal one is the actual error.
    (Against the neighbourhood means instead of the points, clean convex parts are judged
    against a shrunken surface and good meshes get rejected.)
    """
    held = loc.held_out
    if not held.any():
        return True
    ids = lm.points(j)[loc.sample_point[held]]
    n = normals[ids]
    before = loc.samples[held] / loc.scale + loc.centre
    d_before = np.abs(np.einsum("ij,ij->i", before - points[ids], n)).mean()
    d_after = np.abs(np.einsum("ij,ij->i", at_samples[held] - points[ids], n)).mean()
    return bool(d_after < d_before)


def fused_point_targets(points: np.ndarray, lm: LocalMeshes, locs: list[LocalTraining],
                         first: list[tuple[np.ndarray, np.ndarray]],
                         keep_point_weight: float) -> np.ndarray:
    """Per point, the weighted mean of every local mesh's pass-1 output for it (N, 3).

    The point itself joins with weight ``keep_point_weight`` (the authors' code: 1), which keeps
    the second pass anchored to the data where the local meshes disagree.
    """
    tgt, wts, vals = [], [], []
    for j, loc in enumerate(locs):
        pj = lm.points(j)[loc.sample_point]
        tgt.append(pj)
        wts.append(lm.point_weights(j)[loc.sample_point])
        vals.append(first[j][0])
    if keep_point_weight > 0:
        tgt.append(np.arange(len(points)))
        wts.append(np.full(len(points), keep_point_weight))
        vals.append(points)
    t = np.concatenate(tgt)
    return fuse_top_k(t, np.concatenate(wts), np.concatenate(vals), len(points),
                      k=len(t), fallback=points)
