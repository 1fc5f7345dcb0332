"""``generate(observer=...)`` sees the global mesh every N steps and changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.api import MeshObserver, generate
from img_core.config import ImgConfig, scaled_epochs
from img_core.errors import InputError
from img_core.reference import icosphere_reference


def test_an_observer_sees_the_mesh_grow_and_leaves_the_result_alone() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * np.array([0.06, 0.04, 0.03]) + 0.3
    config = scaled_epochs(ImgConfig(), 0.05)
    ref = icosphere_reference(642)
    seen: list[tuple[str, int, np.ndarray]] = []
    kwargs = dict(reference=ref, stages=["global"], config=config, seed=2, device="cpu")
    plain = generate(pts, **kwargs)
    watched = generate(pts, observer=MeshObserver(lambda *a: seen.append(a), every=10), **kwargs)
    np.testing.assert_array_equal(plain.vertices, watched.vertices)
    steps = config.global_map.epochs
    assert [s for _, s, _ in seen] == list(range(10, steps + 1, 10))
    assert {name for name, _, _ in seen} == {"global"}
    assert all(v.shape == (642, 3) for _, _, v in seen)
    # in the input's frame: the last look lies about the cloud, not the unit sphere
    assert np.linalg.norm(seen[-1][2].mean(axis=0) - pts.mean(axis=0)) < 0.02
    with pytest.raises(InputError, match="every must be >= 1"):
        MeshObserver(lambda *a: None, every=0)
