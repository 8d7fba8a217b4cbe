"""A simulated pose tracker (markers on links, seen by a camera), for calibration.

The paper calibrates its sensor model (eq. 2) against tracker poses T_c^t in
the camera frame; `rpgrip.host.calibration.fit_from_tracker_poses` takes them
as ``camera_M_palm_tracker`` (N, 4, 4) and ``camera_M_link_tracker``
{(finger, link): (N, 4, 4)}. Here a tracker is a frame rigidly mounted on a
pybullet link (``link_M_tracker``); each `read()` reports every tracker's pose
in the camera (or world) frame, with noise:

- position: Gaussian, `position_sigma` metres per axis (camera frame);
- rotation: a rotation vector with `rotation_sigma` radians per axis, applied
  in the camera frame;

fresh at every read, from the seed. `TrackerNoise.off()` turns it off.

    tracker = Tracker(world.client, camera_pose=world.camera.true_pose, seed=1)
    tracker.add("palm", robot, palm_link, palm_M_tracker)
    tracker.add((1, 2), robot, finger1_link2, link_M_tracker)
    samples = [tracker.read() for _ in range(n)]   # while the fingers move
    poses = stack(samples)   # {"palm": (n, 4, 4), (1, 2): (n, 4, 4)}
    fit_from_tracker_poses(counts, motor, current, poses.pop("palm"), poses)

A link's frame is its URDF frame (pybullet's link frame, index 4 and 5 of
getLinkState, not the centre of mass); link -1 is the base's URDF frame.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from rpgrip.host.errors import RpgripError
from rpgrip.sim.scenes import Pose

DEG = math.pi / 180.0


class TrackerError(RpgripError, ValueError):
    """A tracker that cannot be read: unknown name, body or link."""


@dataclass(frozen=True)
class TrackerNoise:
    enabled: bool = True
    position_sigma: float = 0.0005  # m per axis (optical marker trackers: ~0.1-1 mm)
    rotation_sigma: float = 0.2 * DEG  # rad per axis

    @staticmethod
    def off() -> TrackerNoise:
        return TrackerNoise(enabled=False)

    def __post_init__(self) -> None:
        for name in ("position_sigma", "rotation_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise TrackerError(f"TrackerNoise.{name} must be >= 0, got {v}")


@dataclass(frozen=True)
class _Mount:
    body: int
    link: int
    link_M_tracker: np.ndarray


def link_pose(client: int, body: int, link: int) -> np.ndarray:
    """world_M_link (4, 4) of a link's URDF frame (link -1: the base)."""
    if link == -1:
        pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=client)
        info = pb.getDynamicsInfo(body, -1, physicsClientId=client)
        # The base's reported pose is its inertial frame's; undo the inertial offset.
        inv_pos, inv_orn = pb.invertTransform(info[3], info[4])
        pos, orn = pb.multiplyTransforms(pos, orn, inv_pos, inv_orn)
    else:
        state = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
        pos, orn = state[4], state[5]
    return Pose((pos[0], pos[1], pos[2]), (orn[0], orn[1], orn[2], orn[3])).matrix


class Tracker:
    """Trackers on links; reads their poses in the camera frame (or the world)."""

    def __init__(
        self,
        client: int,
        camera_pose: Pose | None = None,
        noise: TrackerNoise | None = None,
        seed: int = 0,
    ) -> None:
        self.client = client
        self.camera_pose = camera_pose or Pose()  # world_M_camera; identity: the world
        self.noise = noise if noise is not None else TrackerNoise()
        self._camera_M_world = np.linalg.inv(self.camera_pose.matrix)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7AC4]))
        self._mounts: dict[Hashable, _Mount] = {}

    def add(
        self,
        name: Hashable,
        body: int,
        link: int = -1,
        link_M_tracker: np.ndarray | Pose | None = None,
    ) -> None:
        """Mount tracker `name` on `link` of `body` (-1: the base)."""
        try:
            n_joints = pb.getNumJoints(body, physicsClientId=self.client)
        except pb.error:
            raise TrackerError(f"tracker {name!r}: no body {body} in the world") from None
        if not -1 <= link < n_joints:
            raise TrackerError(
                f"tracker {name!r}: body {body} has links -1..{n_joints - 1}, not {link}"
            )
        if link_M_tracker is None:
            m = np.eye(4)
        elif isinstance(link_M_tracker, Pose):
            m = link_M_tracker.matrix
        else:
            m = np.asarray(link_M_tracker, dtype=float)
            if m.shape != (4, 4):
                raise TrackerError(f"tracker {name!r}: link_M_tracker must be 4x4")
        self._mounts[name] = _Mount(body, link, m)

    @property
    def names(self) -> list[Hashable]:
        return list(self._mounts)

    def true_poses(self, frame: str = "camera") -> dict[Hashable, np.ndarray]:
        """Every tracker's exact pose (4, 4) in the camera (or "world") frame."""
        if frame not in ("camera", "world"):
            raise TrackerError(f"frame {frame!r}: use 'camera' or 'world'")
        out = {}
        for name, m in self._mounts.items():
            world_M_tracker = link_pose(self.client, m.body, m.link) @ m.link_M_tracker
            out[name] = (
                world_M_tracker if frame == "world" else self._camera_M_world @ world_M_tracker
            )
        return out

    def read(self, frame: str = "camera") -> dict[Hashable, np.ndarray]:
        """One measurement: every tracker's pose (4, 4), with noise when enabled."""
        poses = self.true_poses(frame)
        if not (self.noise.enabled and poses):
            return poses
        # Noise in the camera frame; for world readings, taken back to the world.
        to_cam = np.eye(4) if frame == "camera" else self._camera_M_world
        for name, t in poses.items():
            c = to_cam @ t
            rot = Rotation.from_rotvec(self._rng.normal(0.0, self.noise.rotation_sigma, 3))
            c[:3, :3] = rot.as_matrix() @ c[:3, :3]
            c[:3, 3] += self._rng.normal(0.0, self.noise.position_sigma, 3)
            poses[name] = c if frame == "camera" else self.camera_pose.matrix @ c
        return poses


def stack(samples: Sequence[Mapping[Hashable, np.ndarray]]) -> dict[Hashable, np.ndarray]:
    """A list of `read()` results -> {name: (N, 4, 4)}."""
    if not samples:
        raise TrackerError("no samples to stack")
    names = list(samples[0])
    return {n: np.stack([np.asarray(s[n]) for s in samples]) for n in names}
