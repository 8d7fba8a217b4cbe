"""Teaching follows the object the grip moved (planner/teaching.py `follow_object`):
the scan taken before the grip is moved to where a view with the hand closed
sees the object; a view that sees too little, fits badly or moves it too far
leaves the scan as it was, and says why."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from rpgrip.planner.teaching import Scan, TeachingRecord, follow_object

CAMERA = np.array([0.4, 0.2, 0.45])


def _box_faces(size: tuple[float, float, float], step: float = 0.002) -> np.ndarray:
    """A box's faces, standing on z = 0 at the origin, as a turntable sees them all."""
    h = np.asarray(size) / 2
    out = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gu, gv = np.meshgrid(
            np.arange(-h[u], h[u] + 1e-9, step), np.arange(-h[v], h[v] + 1e-9, step)
        )
        for sign in (-1.0, 1.0):
            p = np.zeros((gu.size, 3))
            p[:, u], p[:, v], p[:, axis] = gu.ravel(), gv.ravel(), sign * h[axis]
            out.append(p)
    return np.concatenate(out) + np.array([0.0, 0.0, h[2]])


def _motion(shift: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    t[:3, 3] = shift
    return t


def _moved(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


def test_the_scan_follows_the_object_to_where_the_hand_holds_it() -> None:
    """An asymmetric block (an L of two boxes) moved 8 mm and turned 6 deg by the
    grip; the view sees the faces towards the camera, a finger over one of them
    (its points are the hand's, left out) and a stray body outside the margin:
    the scan lands on the object to well under a millimetre."""
    rng = np.random.default_rng(1)
    arm = _box_faces((0.02, 0.05, 0.04)) + np.array([0.02, 0.035, 0.0])
    block = np.concatenate([_box_faces((0.06, 0.03, 0.04)), arm])
    scan = Scan(block, CAMERA)
    motion = _motion((0.006, -0.005, 0.0), 6.0)
    held = _moved(motion, block)
    facing = (held - held.mean(axis=0)) @ (CAMERA - held.mean(axis=0)) > 0
    seen = held[facing] + rng.normal(scale=0.0007, size=(int(facing.sum()), 3))
    finger = np.c_[np.full(400, held[:, 0].max() + 0.004), rng.uniform(-0.01, 0.01, 400),
                   rng.uniform(0.0, 0.04, 400)]  # fmt: skip
    stray = np.array([[0.5, 0.5, 0.1]] * 50)
    record = TeachingRecord()
    out = follow_object(scan, np.concatenate([seen, finger, stray]), finger, record)
    assert record.not_followed == "", record.not_followed
    assert np.linalg.norm(out.cloud - held, axis=1).mean() < 0.0007
    moved_mm = np.linalg.norm(held - block, axis=1).mean() * 1e3  # its points, on average
    assert abs(record.followed_mm - moved_mm) < 0.5 and abs(record.followed_deg - 6.0) < 0.5
    assert np.allclose(np.asarray(record.followed), motion, atol=1e-3)
    # the camera moves with the object: its view of the object is the same
    assert np.allclose(out.camera, _moved(np.asarray(record.followed), CAMERA))


def test_a_view_that_cannot_follow_leaves_the_scan_as_it_was() -> None:
    block = _box_faces((0.06, 0.03, 0.04))
    scan = Scan(block, CAMERA)
    for view, hand, why in (
        (block[:40], np.zeros((1, 3)) + 1.0, "points of the held object seen"),  # too little
        (block.copy(), block, "points of the held object seen"),  # all hand
        (block + np.random.default_rng(0).normal(scale=0.006, size=block.shape),
         np.zeros((1, 3)) + 1.0, "mm rms"),  # a view that fits badly
    ):  # fmt: skip
        record = TeachingRecord()
        out = follow_object(scan, view, hand, record)
        assert why in record.not_followed, record.not_followed
        assert out is scan and record.followed_mm == 0.0
