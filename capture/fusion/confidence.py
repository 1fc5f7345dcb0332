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

FAIL_OVERLAP = 0.15
"""A registration whose median view overlaps the others less than this has failed."""
WEAK_OVERLAP = 0.2
"""A view overlapping less than this, or under half the median view's share, is weak."""


@dataclass(frozen=True)
class Confidence:
    """``overlap``: (N,) share of each view's points within ``distance`` of another view's;
    ``weak``: the frame indices of weak views; ``warning``: one line naming them, or None."""

    overlap: np.ndarray
    weak: list[int]
    warning: str | None

    def figures(self) -> dict[str, object]:
        return {
            "view_overlap": [round(float(s), 3) for s in self.overlap],
            "overlap_median": float(np.median(self.overlap)),
            "weak_views": self.weak,
            "confident": not self.weak,
        }


def assess(views: list[ViewCloud], transforms: list[np.ndarray], distance: float) -> Confidence:
    """The :class:`Confidence` of ``transforms`` (one (4, 4) per view).

    Raises:
        FusionError: the median view overlaps the others less than 15 %: the views could not
            be registered (a cloud centimetres off is not a result).
    """
    if len(views) < 2:
        return Confidence(np.ones(len(views)), [], None)
    share = overlaps(views, transforms, distance)
    median = float(np.median(share))
    if median < FAIL_OVERLAP:
        raise FusionError(
            f"could not register the {len(views)} views: after registration the median view "
            f"has only {median:.0%} of its points within {1e3 * distance:.0f} mm of the "
            "others (symmetric object, too few views, or the object moved on the turntable)"
        )
    weak_at = np.flatnonzero(share < max(WEAK_OVERLAP, 0.5 * median))
    weak = [int(views[k].index) for k in weak_at]
    warning = None
    if weak:
        listed = ", ".join(f"{views[k].index} ({share[k]:.0%})" for k in weak_at)
        warning = (
            f"registration uncertain for frame(s) {listed}: their overlap with the other views "
            f"is low against a median {median:.0%}; check the cloud"
        )
    return Confidence(share, weak, warning)
