"""A single-view depth camera: point clouds in the world frame, RGB snapshots.

Camera frame (OpenCV): x right, y down, z forward along the optical axis; the
camera's pose is `world_M_camera`. Intrinsics are a pinhole with square pixels
and a vertical field of view (as pybullet's projection), principal point at
the image centre.

pybullet renders the depth buffer d in [0, 1]; metric depth along the optical
axis is z = far * near / (far - (far - near) * d). Pixels where no body is seen
(segmentation -1) are dropped; `bodies` / `exclude` crop the cloud by the
segmentation mask (body ids).

Errors (`CameraNoise`, all off with `CameraNoise.off()` or `enabled=False`):

- depth noise: Gaussian, `depth_sigma` metres on each pixel's metric depth,
  fresh for every image;
- extrinsic calibration error: a fixed rigid error, drawn once from the seed,
  of exactly `extrinsic_position_error` metres and `extrinsic_rotation_error`
  radians (random directions). Images are rendered from the true pose
  (`true_pose`); points are taken to the world with the calibrated pose
  (`calibrated_pose` = true pose composed with the error), as a robot with a
  slightly wrong hand-eye calibration would.

``python -m rpgrip.sim.camera`` times depth images at 320x240 and 640x480 in
the work cell and prints (or, with ``--json PATH``, writes) the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from rpgrip.host.cell import CameraIntrinsics, look_at
from rpgrip.host.errors import RpgripError
from rpgrip.sim.scenes import CAMERA_EYE, CAMERA_TARGET, Pose, Vec3

DEG = math.pi / 180.0


class CameraError(RpgripError, ValueError):
    """Bad camera parameters or a request the camera cannot serve."""


@dataclass(frozen=True)
class Intrinsics(CameraIntrinsics):
    """The cell's pinhole (`CameraIntrinsics`: 640 x 480, a 45 degree vertical
    field of view, Kinect-like 58 x 45 at 4:3) as pybullet renders it, checked."""

    @classmethod
    def of(cls, cell_intrinsics: CameraIntrinsics) -> Intrinsics:
        """The simulated camera with a cell file's intrinsics."""
        i = cell_intrinsics
        return cls(i.width, i.height, i.fov_deg, i.near, i.far)

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise CameraError(f"image size {self.width}x{self.height} must be positive")
        if not 1.0 < self.fov_deg < 170.0:
            raise CameraError(f"fov {self.fov_deg} deg: use 1..170")
        if not 0 < self.near < self.far:
            raise CameraError(f"near {self.near} and far {self.far}: need 0 < near < far")

    def projection(self) -> list[float]:
        """The OpenGL projection matrix, column-major, as pybullet takes it."""
        f = 1.0 / math.tan(self.fov_deg * DEG / 2.0)
        n, fa = self.near, self.far
        p = np.array(
            [
                [f * self.height / self.width, 0, 0, 0],
                [0, f, 0, 0],
                [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)],
                [0, 0, -1, 0],
            ]
        )
        return [float(x) for x in p.flatten(order="F")]

    def metric_depth(self, buffer: np.ndarray) -> np.ndarray:
        """pybullet's depth buffer (0..1) -> depth along the optical axis, m (float64)."""
        d = np.asarray(buffer, dtype=np.float64)
        n, f = self.near, self.far
        return f * n / (f - (f - n) * d)


@dataclass(frozen=True)
class CameraNoise:
    """The camera's errors as named parameters; `enabled=False` turns all off."""

    enabled: bool = True
    depth_sigma: float = 0.001  # m, per pixel, Gaussian
    extrinsic_position_error: float = 0.003  # m, size of the fixed calibration error
    extrinsic_rotation_error: float = 1.0 * DEG  # rad

    @staticmethod
    def off() -> CameraNoise:
        return CameraNoise(enabled=False)

    def __post_init__(self) -> None:
        for name in ("depth_sigma", "extrinsic_position_error", "extrinsic_rotation_error"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise CameraError(f"CameraNoise.{name} must be >= 0, got {v}")


@dataclass(frozen=True)
class DepthFrame:
    """One capture: metric depth (m, inf where nothing is seen), body ids (-1: none)."""

    depth: np.ndarray  # (H, W) float64
    segmentation: np.ndarray  # (H, W) int32
    rgb: np.ndarray | None  # (H, W, 3) uint8 when asked for
    seconds: float  # how long the render took


_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def view_matrix(world_M_camera: Pose) -> list[float]:
    """pybullet's (OpenGL, column-major) view matrix for an OpenCV-frame pose."""
    world_M_gl = world_M_camera.matrix @ _CV_TO_GL
    v = np.linalg.inv(world_M_gl)
    return [float(x) for x in v.flatten(order="F")]


def calibration_error(noise: CameraNoise, seed: int) -> Pose:
    """The fixed extrinsic error (camera frame) that `seed` draws."""
    if not noise.enabled:
        return Pose()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCA1B]))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    rot = Rotation.from_rotvec(axis * noise.extrinsic_rotation_error)
    t = direction * noise.extrinsic_position_error
    q = [float(x) for x in rot.as_quat()]
    return Pose((float(t[0]), float(t[1]), float(t[2])), (q[0], q[1], q[2], q[3]))


class DepthCamera:
    """A depth camera at `pose` (world_M_camera, OpenCV axes) in pybullet world `client`."""

    def __init__(
        self,
        client: int,
        pose: Pose | None = None,
        intrinsics: Intrinsics | None = None,
        noise: CameraNoise | None = None,
        seed: int = 0,
        renderer: int | None = None,
    ) -> None:
        self.client = client
        self.true_pose = pose if pose is not None else look_at(CAMERA_EYE, CAMERA_TARGET)
        self.intrinsics = intrinsics or Intrinsics()
        self.noise = noise if noise is not None else CameraNoise()
        self.seed = seed
        self.error = calibration_error(self.noise, seed)
        self.calibrated_pose = self.true_pose @ self.error
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0xD3E7]))
        if renderer is None:
            gui = pb.getConnectionInfo(physicsClientId=client).get("connectionMethod") == pb.GUI
            renderer = pb.ER_BULLET_HARDWARE_OPENGL if gui else pb.ER_TINY_RENDERER
        self.renderer = renderer
        # Where in pixel (col, row) the renderer samples, from the image's top-left
        # corner: ER_TINY_RENDERER rasterises bottom-up at integer coordinates, so
        # pixel (i, j) is seen at (i, j + 1) (measured: a plane and a box come back
        # exact to float precision); OpenGL samples pixel centres.
        self.pixel_offset = (0.0, 1.0) if renderer == pb.ER_TINY_RENDERER else (0.5, 0.5)
        i = self.intrinsics
        du, dv = self.pixel_offset
        # The ray (z = 1) of each pixel, camera frame: back-projection is one multiply.
        u = (np.arange(i.width) + du - i.cx) / i.fx
        v = (np.arange(i.height) + dv - i.cy) / i.fy
        self._rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), axis=-1)

    def draw_extrinsic_error(self, seed: int) -> None:
        """Redraw the fixed extrinsic (hand-eye) error from `seed`: the camera is one
        device across scenes whose depth noise has its own seed."""
        self.error = calibration_error(self.noise, seed)
        self.calibrated_pose = self.true_pose @ self.error

    @property
    def K(self) -> np.ndarray:
        """The camera matrix in the OpenCV convention (pixel (i, j) at coordinates
        (i, j)): projects camera-frame points onto this camera's pixels."""
        i, (du, dv) = self.intrinsics, self.pixel_offset
        return np.array([[i.fx, 0.0, i.cx - du], [0.0, i.fy, i.cy - dv], [0.0, 0.0, 1.0]])

    @staticmethod
    def looking_at(
        client: int,
        eye: Vec3 = CAMERA_EYE,
        target: Vec3 = CAMERA_TARGET,
        **kw: Any,
    ) -> DepthCamera:
        try:
            pose = look_at(eye, target)
        except ValueError as exc:
            raise CameraError(str(exc)) from None
        return DepthCamera(client, pose, **kw)

    def _render(self, pose: Pose, intr: Intrinsics) -> tuple[Any, ...]:
        return tuple(
            pb.getCameraImage(
                intr.width,
                intr.height,
                viewMatrix=view_matrix(pose),
                projectionMatrix=intr.projection(),
                renderer=self.renderer,
                physicsClientId=self.client,
            )
        )

    def capture(self, rgb: bool = False) -> DepthFrame:
        """Render from the true pose; depth noise applied when enabled."""
        i = self.intrinsics
        t0 = time.perf_counter()
        _, _, colour, depth_buf, seg = self._render(self.true_pose, i)
        seconds = time.perf_counter() - t0
        shape = (i.height, i.width)
        depth = i.metric_depth(np.reshape(depth_buf, shape))
        segmentation = np.reshape(np.asarray(seg, dtype=np.int32), shape)
        if self.noise.enabled and self.noise.depth_sigma > 0:
            depth = depth + self._rng.normal(0.0, self.noise.depth_sigma, shape)
        depth[segmentation < 0] = np.inf
        image = None
        if rgb:
            image = np.reshape(np.asarray(colour, dtype=np.uint8), (i.height, i.width, 4))[
                ..., :3
            ].copy()
        return DepthFrame(depth, segmentation, image, seconds)

    def point_cloud(
        self,
        frame: DepthFrame | None = None,
        *,
        bodies: Sequence[int] | None = None,
        exclude: Sequence[int] = (),
        camera_frame: bool = False,
        max_depth: float | None = None,
    ) -> np.ndarray:
        """The cloud (N, 3) float64, world frame (through the calibrated pose) unless
        `camera_frame`. `bodies` keeps only those body ids; `exclude` drops some."""
        frame = frame if frame is not None else self.capture()
        keep = np.isfinite(frame.depth) & (frame.depth > 0)
        if max_depth is not None:
            keep &= frame.depth <= max_depth
        if bodies is not None:
            keep &= np.isin(frame.segmentation, np.asarray(list(bodies), dtype=np.int32))
        if exclude:
            keep &= ~np.isin(frame.segmentation, np.asarray(list(exclude), dtype=np.int32))
        pts = self._rays[keep] * frame.depth[keep][:, None]
        if camera_frame:
            return np.ascontiguousarray(pts, dtype=np.float64)
        m = self.calibrated_pose.matrix
        return np.ascontiguousarray(pts @ m[:3, :3].T + m[:3, 3], dtype=np.float64)

    def rgb(self) -> np.ndarray:
        """An RGB image (H, W, 3) uint8 from the camera."""
        frame = self.capture(rgb=True)
        assert frame.rgb is not None
        return frame.rgb


def render_rgb(
    client: int,
    eye: Vec3,
    target: Vec3,
    intrinsics: Intrinsics | None = None,
    renderer: int = pb.ER_TINY_RENDERER,
) -> np.ndarray:
    """An RGB snapshot (H, W, 3) uint8 from any viewpoint (no noise)."""
    i = intrinsics or Intrinsics()
    out = pb.getCameraImage(
        i.width,
        i.height,
        viewMatrix=view_matrix(look_at(eye, target)),
        projectionMatrix=i.projection(),
        renderer=renderer,
        physicsClientId=client,
    )
    return np.reshape(np.asarray(out[2], dtype=np.uint8), (i.height, i.width, 4))[..., :3].copy()


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB image as PNG atomically (a crash leaves no half file)."""
    import matplotlib.image as mpimg

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".png")
    os.close(fd)
    try:
        mpimg.imsave(tmp, np.asarray(image, dtype=np.uint8))
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def bench(repeats: int = 10, scene: str = "grasp", seed: int = 0) -> dict[str, Any]:
    """Seconds per depth image (render + metric depth + cloud) in a scene."""
    from rpgrip.sim.world import World

    results: dict[str, Any] = {"scene": scene, "repeats": repeats, "renderer": "ER_TINY_RENDERER"}
    with World.from_scene(scene, seed=seed) as world:
        for w, h in ((320, 240), (640, 480)):
            cam = DepthCamera(world.client, intrinsics=Intrinsics(w, h), seed=seed)
            cam.point_cloud()  # warm up
            render, total, points = [], [], 0
            for _ in range(repeats):
                t0 = time.perf_counter()
                frame = cam.capture()
                points = len(cam.point_cloud(frame))
                total.append(time.perf_counter() - t0)
                render.append(frame.seconds)
            results[f"{w}x{h}"] = {
                "render_s_median": float(np.median(render)),
                "total_s_median": float(np.median(total)),
                "points": points,
            }
    return results


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="time the simulated depth camera")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--scene", default="grasp")
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args(argv)
    res = bench(args.repeats, args.scene)
    if args.json:
        from rpgrip.host.files import write_json_atomic

        write_json_atomic(args.json, res)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
