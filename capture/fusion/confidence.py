"""How far to trust a registration: each view's overlap with the others, as placed.

A view laid where it belongs has most of its points on the surface the other views saw; a
mis-registered one (a symmetric object fooling the turn search, a view whose object was moved)
has few. Too little overlap overall fails the fusion; a few weak views give a warning that
names them, carried in the report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture.errors import FusionError
from capture.fusion.free import overlaps
from capture.fusion.register import ViewCloud
from capture.fusion.visibility import agreement

FAIL_OVERLAP = 0.15
"""A registration whose median view overlaps the others less than this has failed."""
FAIL_SEEN_THROUGH = 0.3
"""... or whose median view has more than this share of its points in others' free space."""
WEAK_SEEN_THROUGH = 0.15
"""A view with more than this share of its points seen through by other cameras is weak, and
so is one seen through over three times as much as the best quarter of the views (and > 6 %)."""
WEAK_OVERLAP = 0.2
"""A view overlapping less than this, or under half the median view's share, is weak."""


@dataclass(frozen=True)
class Confidence:
    """``overlap``: (N,) share of each view's points within ``distance`` of another view's;
    ``weak``: the frame indices of weak views; ``warning``: one line naming them, or None."""

    overlap: np.ndarray
    seen_through: np.ndarray
    """(N,) share of each view's points other cameras saw through (:func:`contradictions`)."""
    weak: list[int]
    warning: str | None

    def figures(self) -> dict[str, object]:
        return {
            "view_overlap": [round(float(s), 3) for s in self.overlap],
            "view_seen_through": [round(float(s), 3) for s in self.seen_through],
            "overlap_median": float(np.median(self.overlap)),
            "weak_views": self.weak,
            "confident": not self.weak,
        }


def contradictions(
    views: list[ViewCloud], transforms: list[np.ndarray], free: float, voters: int = 8
) -> np.ndarray:
    """(N,) share of each view's points that other cameras saw through, as placed.

    Each view's registration points, moved by its transform, are tested against the depth
    images of up to ``voters`` other views (moved by theirs): a point more than ``free`` in
    front of what a camera measured there lies in its free space. Right placements score near
    0 whatever the object's shape; a view slid along a smooth surface or turned the wrong way
    scores high, where a nearest-neighbour overlap would not notice.
    """
    out = np.zeros(len(views))
    sights = [v.sight for v in views if v.sight is not None]
    if len(sights) < len(views):
        return out
    placed_views = [s.moved(t) for s, t in zip(sights, transforms)]
    for k, (v, t) in enumerate(zip(views, transforms)):
        pts = (v.reg_points @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
        others = [j for j in range(len(views)) if j != k]
        pick = np.unique(np.linspace(0, len(others) - 1, min(voters, len(others))).round())
        shares = [float(np.mean(agreement(placed_views[others[int(i)]], pts, free, free)[1]))
                  for i in pick]  # fmt: skip
        out[k] = float(np.mean(shares)) if shares else 0.0
    return out


def assess(
    views: list[ViewCloud],
    transforms: list[np.ndarray],
    distance: float,
    share: np.ndarray | None = None,
) -> Confidence:
    """The :class:`Confidence` of ``transforms`` (one (4, 4) per view).

    share: the views' :func:`~capture.fusion.free.overlaps` under ``transforms`` when the
    caller has them already (they are measured otherwise).

    Raises:
        FusionError: the median view overlaps the others less than 15 %: the views could not
            be registered (a cloud centimetres off is not a result).
    """
    if len(views) < 2:
        return Confidence(np.ones(len(views)), np.zeros(len(views)), [], None)
    if share is None:
        share = overlaps(views, transforms, distance)
    seen_through = contradictions(views, transforms, 2.5 * distance)
    median = float(np.median(share))
    if median < FAIL_OVERLAP or float(np.median(seen_through)) > FAIL_SEEN_THROUGH:
        raise FusionError(
            f"could not register the {len(views)} views: after registration the median view "
            f"has {median:.0%} of its points within {1e3 * distance:.0f} mm of the others and "
            f"{float(np.median(seen_through)):.0%} where other cameras saw empty space "
            "(symmetric object, too few views, or the object moved on the turntable)"
        )
    # Seen through far more than the better-placed views are: a view placed wrong, even where
    # all views see some free-space noise.
    through_bar = min(WEAK_SEEN_THROUGH, max(0.06, 3.0 * float(np.percentile(seen_through, 25))))
    weak_at = np.flatnonzero((share < max(WEAK_OVERLAP, 0.5 * median))
                             | (seen_through > through_bar))  # fmt: skip
    weak = [int(views[k].index) for k in weak_at]
    warning = None
    if weak:
        listed = ", ".join(f"{views[k].index} ({share[k]:.0%} overlap, {seen_through[k]:.0%} "
                           "seen through)" for k in weak_at)  # fmt: skip
        warning = (
            f"registration uncertain for frame(s) {listed}, against a median view's "
            f"{median:.0%} overlap; check the cloud"
        )
    return Confidence(share, seen_through, weak, warning)
