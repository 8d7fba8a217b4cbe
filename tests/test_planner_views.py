"""Demonstrations scanned from several views: stored per view, normals oriented
towards each view's own camera (one camera for all would flip the far side)."""

from __future__ import annotations

import numpy as np
import pytest

from rpgrip.host.motor_command import MotorCommand
from rpgrip.planner.demonstration import Demonstration, DemonstrationError
from rpgrip.planner.model import demonstration_features

MOTOR = MotorCommand(travel_m={0: 0.01, 1: 0.01, 2: 0.01}, current_a={0: 0.5, 1: 0.3, 2: 0.3})


def _hemispheres(n: int = 3000, radius: float = 0.04) -> tuple[np.ndarray, np.ndarray]:
    """A sphere's two halves (x > 0 and x < 0) with the view index of each point."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d, (d[:, 0] < 0).astype(np.intp)


def _demo(views: np.ndarray | None, cameras: np.ndarray | None, cloud: np.ndarray) -> Demonstration:
    h_w = np.eye(4)
    h_w[:3, 3] = (0, 0, 0.2)
    return Demonstration(cloud=cloud, camera=np.array([1.0, 0, 0]), h_w=h_w, h_c=np.zeros(14),
                         motor=MOTOR, object_name="ball", views=views, cameras=cameras)  # fmt: skip


def test_each_view_orients_its_normals_to_its_camera(tmp_path):
    cloud, views = _hemispheres()
    cameras = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    demo = Demonstration.load(_demo(views, cameras, cloud).save(tmp_path / "d.npz"))
    assert np.array_equal(demo.views, views) and np.allclose(demo.cameras, cameras)
    feats = demonstration_features(demo)
    outward = np.einsum("ij,ij->i", feats.normals, feats.p) > 0
    assert outward.mean() > 0.97  # both halves face out
    assert (feats.p[:, 0] < 0).sum() > 0.3 * len(feats)  # the far half is there
    one_camera = demonstration_features(_demo(None, None, cloud))
    far = one_camera.p[:, 0] < -0.02
    assert (np.einsum("ij,ij->i", one_camera.normals[far], one_camera.p[far]) < 0).mean() > 0.9


def test_malformed_views_are_typed_errors():
    cloud, views = _hemispheres(500)
    with pytest.raises(DemonstrationError, match="together"):
        _demo(views, None, cloud)
    with pytest.raises(DemonstrationError, match="view indices"):
        _demo(views + 5, np.zeros((2, 3)), cloud)
    with pytest.raises(DemonstrationError, match="one integer per point"):
        _demo(views[:10], np.zeros((2, 3)), cloud)
