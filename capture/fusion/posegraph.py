"""Registration without turntable angles: neighbour ICP, loop closure, Open3D pose graph."""

from __future__ import annotations

import itertools
import logging

import numpy as np

from capture.fusion.config import FusionConfig
from capture.fusion.refine import refine_turns
from capture.fusion.register import (
    PairResult,
    Registration,
    ViewCloud,
    _wrap,
    azimuths,
    icp_pair,
    pair_at,
    sample_rows,
    scan_turn,
)
from capture.fusion.turntable import (
    Plane,
    axis_from_motions,
    rotation_about_axis,
    signed_turn_deg,
)
from capture.fusion.visibility import turn_scores

log = logging.getLogger(__name__)

_PEAKS = 3
"""Candidate turns per neighbour pair that ICP starts from."""
_SCAN_SAMPLES = 400
"""Points of each view scored per candidate turn: enough to rank turns, cheap to project."""


class _Scanner:
    """Turn searches between views about the first-guess axis, scored by what the cameras saw.

    A candidate turn lays one view's points into the other's depth image and back (see
    :func:`capture.fusion.visibility.turn_scores`); views without a depth image fall back to
    the mean capped nearest-neighbour distance (:func:`scan_turn`).
    """

    def __init__(self, views: list[ViewCloud], plane: Plane, centre: np.ndarray,
                 config: FusionConfig) -> None:  # fmt: skip
        from scipy.spatial import cKDTree

        self.views = views
        self.trees = [cKDTree(v.reg_points) for v in views]
        self.samples = [sample_rows(v.reg_points, _SCAN_SAMPLES) for v in views]
        self.centre, self.normal = centre, plane.normal
        self.cap = config.icp_distance
        # Tight for a confirmation (a smooth object turned wrong still lies within a loose
        # band of itself), loose for a contradiction (the axis guess may be a little off).
        self.surface, self.free = 0.75 * config.icp_distance, 2.5 * config.icp_distance

    def scores(self, source: int, target: int, angles: np.ndarray) -> np.ndarray:
        """(A,) how well each turn (degrees) lays view ``source`` onto ``target`` (high: well)."""
        s, t = self.views[source], self.views[target]
        if s.sight is None or t.sight is None:
            return -np.array([scan_turn(self.samples[source], self.trees[target], self.centre,
                                        self.normal, np.array([a]), self.cap)[1]
                              for a in angles])  # fmt: skip
        args = (self.centre, self.normal)
        there = turn_scores(self.samples[source], t.sight, *args, angles, self.surface, self.free)
        back = turn_scores(self.samples[target], s.sight, *args, -angles, self.surface, self.free)
        return there + back

    def best(self, source: int, target: int, angles: np.ndarray) -> float:
        """The turn (degrees) among ``angles`` that best lays view ``source`` onto ``target``."""
        return float(angles[int(np.argmax(self.scores(source, target, angles)))])


def _initial_turns(
    scanner: _Scanner, n_views: int, config: FusionConfig, nominal: list[float] | None = None
) -> list[list[float]]:
    """Candidate turns (degrees, best first) about the first-guess axis laying view k onto k - 1.

    Without ``nominal`` angles the whole circle (up to ``max_step_deg`` either way) is
    searched; with them, ``angle_window_deg`` around the turn they predict, in either sense
    (a user's angles may count the other way). A turntable turns one way: once the majority
    sense is known, only turns of that sense are kept (a symmetric object can fool a search).
    Each pair keeps its best few separate peaks: a smooth object scores a wrong turn nearly as
    well as the right one, and ICP from each tells them apart.
    """
    step = config.scan_step_deg
    reach = min(config.max_step_deg, 180.0)
    # The whole circle once (-180 and 180 are the same turn), or up to +-reach.
    full = np.arange(-reach, reach + (0.0 if reach >= 180.0 else 0.5 * step), step)
    window = np.arange(-config.angle_window_deg, config.angle_window_deg + 0.5 * step, step)
    grids = []
    for k in range(1, n_views):
        if nominal is None:
            grids.append(full)
        else:
            gap = _wrap(nominal[k - 1] - nominal[k])
            both = np.concatenate([gap + window, -gap + window])
            grids.append(np.array([_wrap(a) for a in both]))
    scores = [scanner.scores(k, k - 1, grids[k - 1]) for k in range(1, n_views)]
    best = [float(g[int(np.argmax(sc))]) for g, sc in zip(grids, scores)]
    sense = np.sign(np.median(best)) if best else 0.0
    out = []
    for g, sc in zip(grids, scores):
        if sense != 0 and np.any(np.sign(g) == sense):
            keep = np.sign(g) == sense
            g, sc = g[keep], sc[keep]
        out.append(_peaks(g, sc, _PEAKS, 3.0 * step))
    return out


def _peaks(angles: np.ndarray, scores: np.ndarray, n: int, apart: float) -> list[float]:
    """The ``n`` best-scoring angles at least ``apart`` degrees from each other."""
    chosen: list[float] = []
    for i in np.argsort(-scores):
        a = float(angles[i])
        if all(abs(_wrap(a - c)) >= apart for c in chosen):
            chosen.append(a)
            if len(chosen) == n:
                break
    return chosen


def _odometry(scanner: _Scanner, clouds, k: int, turns: list[float],
              config: FusionConfig) -> PairResult:  # fmt: skip
    """ICP of view k onto view k - 1 from each candidate turn; the best converged one.

    Views a quarter turn apart overlap little, and ICP can slide tens of degrees along the
    surface. Each start's result is judged by its ICP fitness plus the cameras' agreement
    (the turn score) at the turn it converged to; a result that slid far from its start
    counts only when it still scores at least as well as the start.
    """
    best: tuple[float, PairResult] | None = None
    for turn in turns:
        init = rotation_about_axis(scanner.centre, scanner.normal, turn)
        r = icp_pair(clouds[k], clouds[k - 1], init, config)
        got = signed_turn_deg(r.transform, scanner.normal)
        here, start = scanner.scores(k, k - 1, np.array([got, turn]))
        if abs(_wrap(got - turn)) > max(3.0 * config.scan_step_deg, 5.0) and here < start:
            r, here = pair_at(clouds[k], clouds[k - 1], init, config), start
        value = r.fitness + here
        if best is None or value > best[0]:
            best = (value, r)
    assert best is not None
    return best[1]


def _loop_candidates(az: np.ndarray, limit: float) -> list[tuple[int, int]]:
    """Pairs (j, i), j in the second half of the sequence after i, whose estimated turns
    (degrees, (N,)) are within ``limit``; for each i only the closest j."""
    n = len(az)
    pairs = []
    for i in range(n):
        gaps = [(abs(_wrap(az[j] - az[i])), j) for j in range(i + 2, n) if j - i > n / 2]
        gaps = [g for g in gaps if g[0] <= limit]
        if gaps:
            pairs.append((min(gaps)[1], i))
    return pairs


def pose_graph_registration(
    views: list[ViewCloud],
    plane: Plane,
    centre: np.ndarray,
    config: FusionConfig,
    progress=None,
) -> Registration:
    """Register views by ICP between neighbours plus loop closures over the revolution.

    Args:
        views: the views in reading order, in the common frame after their initial guess.
        plane: the disc plane (its normal is the turntable axis direction).
        centre: (3,) first guess of where the axis meets the plane.
        config: ICP and loop closure settings.
        progress: ``progress("register", done, total)`` per ICP pair.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    n_views = len(views)
    clouds = [v.cloud() for v in views]
    scanner = _Scanner(views, plane, centre, config)
    known = [v.turntable_deg for v in views if v.turntable_deg is not None]
    nominal = [float(a) for a in known] if len(known) == n_views else None
    turns = _initial_turns(scanner, n_views, config, nominal)
    odometry: list[PairResult] = []
    for k in range(1, n_views):
        odometry.append(_odometry(scanner, clouds, k, turns[k - 1], config))
        if progress is not None:
            progress("register", k, n_views - 1)
    chain = [np.eye(4)]
    for r in odometry:
        chain.append(chain[-1] @ r.transform)

    # Loop closures: views far apart in the sequence that face the camera alike again. The
    # neighbour chain drifts (worst under heavy noise), so the search is wide and each
    # candidate is started from a fresh turn search around the chain's estimate.
    az = azimuths([c @ v.initial for c, v in zip(chain, views)], plane.normal)
    steps = np.abs([_wrap(b - a) for a, b in itertools.pairwise(az)])
    step = float(np.median(steps)) if len(steps) else 0.0
    limit = max(config.loop_closure_deg, 1.5 * step)
    loops: list[tuple[int, int, PairResult]] = []
    search = np.arange(-config.loop_search_deg, config.loop_search_deg + 1e-9, config.scan_step_deg)
    for j, i in _loop_candidates(az, limit + config.loop_search_deg):
        guess = _wrap(float(az[j] - az[i]))
        turn = scanner.best(j, i, guess + search)
        r = icp_pair(clouds[j], clouds[i], rotation_about_axis(centre, plane.normal, turn), config)
        close = abs(signed_turn_deg(r.transform, plane.normal)) <= limit
        if r.fitness >= config.loop_min_fitness and close:
            loops.append((j, i, r))

    graph = reg.PoseGraph()
    for pose in chain:
        graph.nodes.append(reg.PoseGraphNode(pose))
    for k, r in enumerate(odometry, start=1):
        graph.edges.append(reg.PoseGraphEdge(k, k - 1, r.transform, r.information, uncertain=False))
    for j, i, r in loops:
        graph.edges.append(reg.PoseGraphEdge(j, i, r.transform, r.information, uncertain=True))
    if loops:
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=config.icp_distance,
            edge_prune_threshold=0.25,
            preference_loop_closure=1.0,
            reference_node=0,
        )
        reg.global_optimization(
            graph,
            reg.GlobalOptimizationLevenbergMarquardt(),
            reg.GlobalOptimizationConvergenceCriteria(),
            option,
        )
    poses = [np.asarray(node.pose) for node in graph.nodes]
    first = np.linalg.inv(poses[0])
    transforms = [first @ p for p in poses]
    motions = [t @ v.initial for t, v in zip(transforms, views)]
    axis_point = axis_from_motions(motions, plane, None)
    refined: dict[str, float] = {}
    if config.constrain_to_axis and axis_point is not None:
        # A fixed camera sees the object only turn about the axis: keep just that turn of
        # each estimate, dropping the tilts and shifts ICP cannot tell from noise.
        turns_now = azimuths(transforms, plane.normal)
        if config.refine_iterations > 0:
            turns_now, axis_point, refined = refine_turns(
                views, turns_now, plane, axis_point, config
            )
        transforms = [rotation_about_axis(axis_point, plane.normal, t) for t in turns_now]
    log.debug("pose graph: %d views, %d loop closures", n_views, len(loops))
    figures = {
        "loop_closures": len(loops),
        "odometry_fitness_mean": float(np.mean([r.fitness for r in odometry])) if odometry else 0.0,
        "initial_turns_deg": [round(float(t[0]), 2) for t in turns],
        "odometry_turns_deg": [round(signed_turn_deg(r.transform, plane.normal), 2)
                               for r in odometry],
        "final_turns_deg": [round(float(t), 2) for t in azimuths(transforms, plane.normal)],
        **refined,
    }
    return Registration(transforms, axis_point, 0, figures)
