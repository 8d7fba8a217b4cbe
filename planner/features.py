"""Surface features x = (p, q, r) of a point cloud (paper section IV, DESIGN "Planner").

Per point, after voxel downsampling:

- p: position (world frame, metres);
- normals: unit surface normal, oriented towards the camera;
- r = (k1, k2): principal curvatures (1/m), k1 >= k2, positive where the surface
  bends away from its normal (a sphere seen from outside has k1 = k2 = 1/R);
- q: unit quaternion (x, y, z, w), scalar last as scipy and pybullet, canonical
  sign w >= 0, of the frame whose columns are (d1, d2, n): d1 the principal
  direction of k1, d2 = n x d1 the direction of k2, n the normal (right-handed).

Normals come from a batched PCA over a radius neighbourhood (scipy cKDTree, at most
`max_neighbours` nearest points within `radius`); curvatures from a batched
least-squares quadric fit w = a u^2 + b uv + c v^2 + d u + e v + f in the PCA
tangent frame. No per-point Python loops.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rpgrip.planner.errors import (
    CloudError,
    EmptyCloudError,
    FeaturesFileError,
    NonFiniteCloudError,
    SparseCloudError,
    TooFewPointsError,
)

FloatArray = NDArray[np.float64]

FEATURES_FORMAT = "rpgrip.surface_features"
FEATURES_VERSION = 1

# Defaults (FACTS.md, Golem: curvature radius 15 mm); a 3 mm voxel keeps ~50-80
# points in a 15 mm disc of surface.
DEFAULT_VOXEL_SIZE = 0.003
DEFAULT_RADIUS = 0.015
DEFAULT_MIN_NEIGHBOURS = 10
DEFAULT_MAX_NEIGHBOURS = 64
DEFAULT_MIN_POINTS = 20
_CHUNK = 8192  # points per batch of the quadric fit (bounds memory: chunk * K * 6 floats)


@dataclass(frozen=True)
class SurfaceFeatures:
    """Surface features of N points: arrays p (N,3), q (N,4) xyzw, r (N,2), normals (N,3)."""

    p: FloatArray
    q: FloatArray
    r: FloatArray
    normals: FloatArray

    def __post_init__(self) -> None:
        n = self.p.shape[0] if self.p.ndim == 2 else -1
        shapes = {"p": (n, 3), "q": (n, 4), "r": (n, 2), "normals": (n, 3)}
        for name, shape in shapes.items():
            a = getattr(self, name)
            if a.shape != shape:
                raise CloudError(f"SurfaceFeatures.{name} has shape {a.shape}, expected {shape}")

    def __len__(self) -> int:
        return int(self.p.shape[0])

    def frames(self) -> FloatArray:
        """Rotation matrices (N,3,3) with columns (d1, d2, normal)."""
        if len(self) == 0:
            return np.zeros((0, 3, 3))
        return np.asarray(Rotation.from_quat(self.q).as_matrix(), dtype=np.float64)

    @property
    def k1(self) -> FloatArray:
        return self.r[:, 0]

    @property
    def k2(self) -> FloatArray:
        return self.r[:, 1]

    def save(self, path: str | Path) -> None:
        """Write the features to a versioned .npz file."""
        try:
            np.savez_compressed(
                Path(path),
                format=np.array(FEATURES_FORMAT),
                version=np.array(FEATURES_VERSION),
                p=self.p,
                q=self.q,
                r=self.r,
                normals=self.normals,
            )
        except OSError as e:
            raise FeaturesFileError(f"cannot write features to {path}: {e}") from e

    @classmethod
    def load(cls, path: str | Path) -> SurfaceFeatures:
        """Read features written by `save`; a missing, corrupt or other-version file
        raises FeaturesFileError."""
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as e:
            raise FeaturesFileError(f"cannot read features file {path}: {e}") from e
        if str(data.get("format", "")) != FEATURES_FORMAT:
            raise FeaturesFileError(f"{path} is not an rpgrip surface-features file")
        version = int(data.get("version", -1))
        if version != FEATURES_VERSION:
            raise FeaturesFileError(
                f"{path} has features format version {version}, this rpgrip reads "
                f"{FEATURES_VERSION}: recompute the features"
            )
        try:
            return cls(
                p=np.asarray(data["p"], dtype=np.float64),
                q=np.asarray(data["q"], dtype=np.float64),
                r=np.asarray(data["r"], dtype=np.float64),
                normals=np.asarray(data["normals"], dtype=np.float64),
            )
        except KeyError as e:
            raise FeaturesFileError(f"{path} lacks the array {e}") from e
        except CloudError as e:
            raise FeaturesFileError(f"{path}: {e}") from e


def validate_cloud(points: ArrayLike, min_points: int = DEFAULT_MIN_POINTS) -> FloatArray:
    """The cloud as a float64 (N,3) array, or a typed error: EmptyCloudError,
    NonFiniteCloudError, TooFewPointsError, CloudError (wrong shape or type)."""
    try:
        a = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CloudError(f"the point cloud is not a numeric array: {e}") from e
    if a.size == 0:
        raise EmptyCloudError("the point cloud is empty")
    if a.ndim != 2 or a.shape[1] != 3:
        raise CloudError(f"the point cloud must have shape (N, 3), got {a.shape}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise NonFiniteCloudError(
            f"{int(bad.sum())} of {a.shape[0]} points have NaN or infinite coordinates"
        )
    if a.shape[0] < min_points:
        raise TooFewPointsError(
            f"the point cloud has {a.shape[0]} points, surface features need at least {min_points}"
        )
    return a


def voxel_downsample(points: FloatArray, voxel_size: float) -> FloatArray:
    """Voxel-grid downsampling through open3d (centroid per occupied voxel)."""
    if voxel_size <= 0:
        return points
    # A copy: open3d refuses read-only arrays (np.load(mmap_mode="r"), frozen caches).
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(points, dtype=np.float64)))
    return np.asarray(pcd.voxel_down_sample(float(voxel_size)).points, dtype=np.float64)


def _neighbourhoods(
    pts: FloatArray, radius: float, max_neighbours: int
) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """Indices (N,K) of up to K nearest points within radius (self included) and
    their validity mask; missing entries point at index N."""
    tree = cKDTree(pts)
    k = min(max_neighbours, pts.shape[0])
    _, idx = tree.query(pts, k=k, distance_upper_bound=radius, workers=-1)
    idx = np.asarray(idx, dtype=np.intp).reshape(pts.shape[0], k)
    return idx, idx < pts.shape[0]


def _pca_frames(
    pts: FloatArray, idx: NDArray[np.intp], mask: NDArray[np.bool_]
) -> tuple[FloatArray, FloatArray]:
    """Batched PCA of the neighbourhoods: (normal, major tangent), each (N,3)."""
    padded = np.vstack([pts, np.zeros((1, 3))])
    nb = padded[idx]  # (N,K,3)
    m = mask[..., None].astype(np.float64)
    cnt = m.sum(axis=1)  # (N,1)
    mean = (nb * m).sum(axis=1) / cnt
    d = (nb - mean[:, None, :]) * m
    # Batched matmuls, not einsum "nki,nkj->nij": the same sums, 4-30x faster.
    cov = np.matmul(np.swapaxes(d, 1, 2), d) / cnt[..., None]
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    return vecs[:, :, 0], vecs[:, :, 2]


def _quadric_curvatures(
    pts: FloatArray,
    centres: FloatArray,
    idx: NDArray[np.intp],
    mask: NDArray[np.bool_],
    n: FloatArray,
    t1: FloatArray,
    radius: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Batched quadric fit in the frame (t1, t2 = n x t1, n): principal curvatures
    k1 >= k2 (N,) each and the principal direction d1 (N,3) of k1."""
    t2 = np.cross(n, t1)
    padded = np.vstack([pts, np.zeros((1, 3))])
    rel = (padded[idx] - centres[:, None, :]) / radius  # scaled for conditioning
    u = np.einsum("nkj,nj->nk", rel, t1)
    v = np.einsum("nkj,nj->nk", rel, t2)
    w = np.einsum("nkj,nj->nk", rel, n)
    m = mask.astype(np.float64)
    a = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=-1) * m[..., None]
    at = np.swapaxes(a, 1, 2)
    ata = np.matmul(at, a) + 1e-9 * np.eye(6)
    atb = np.matmul(at, (w * m)[..., None])[..., 0]
    coef = np.linalg.solve(ata, atb[..., None])[..., 0]
    # Shape operator S = -Hessian of w (curvature positive when bending away from n).
    s11 = -2.0 * coef[:, 0] / radius
    s12 = -coef[:, 1] / radius
    s22 = -2.0 * coef[:, 2] / radius
    mean = 0.5 * (s11 + s22)
    half = np.hypot(0.5 * (s11 - s22), s12)
    theta = 0.5 * np.arctan2(2.0 * s12, s11 - s22)
    d1 = np.cos(theta)[:, None] * t1 + np.sin(theta)[:, None] * t2
    return mean + half, mean - half, d1


def frames_to_quaternions(d1: FloatArray, d2: FloatArray, n: FloatArray) -> FloatArray:
    """Unit quaternions (N,4) xyzw, w >= 0, of the frames with columns (d1, d2, n)."""
    rot = np.stack([d1, d2, n], axis=-1)
    q = np.asarray(Rotation.from_matrix(rot).as_quat(), dtype=np.float64).reshape(-1, 4)
    q[q[:, 3] < 0] *= -1.0
    return q


def compute_features(
    points: ArrayLike,
    camera: ArrayLike,
    *,
    voxel_size: float = DEFAULT_VOXEL_SIZE,
    radius: float = DEFAULT_RADIUS,
    min_neighbours: int = DEFAULT_MIN_NEIGHBOURS,
    max_neighbours: int = DEFAULT_MAX_NEIGHBOURS,
    min_points: int = DEFAULT_MIN_POINTS,
) -> SurfaceFeatures:
    """Surface features of a world-frame cloud (N,3) seen from `camera` (3,).

    Points whose radius neighbourhood holds fewer than `min_neighbours` points are
    dropped; if that is most of the cloud, SparseCloudError. Bad input raises the
    typed errors of `validate_cloud`."""
    pts = validate_cloud(points, min_points)
    cam = np.asarray(camera, dtype=np.float64)
    if cam.shape != (3,) or not np.isfinite(cam).all():
        raise CloudError(f"the camera position must be 3 finite numbers, got {camera!r}")
    if not (radius > 0 and np.isfinite(radius)):
        raise CloudError(f"the neighbourhood radius must be positive, got {radius}")
    if min_neighbours < 6 or max_neighbours < min_neighbours:
        raise CloudError(
            f"need 6 <= min_neighbours <= max_neighbours (a quadric has 6 coefficients), "
            f"got {min_neighbours}, {max_neighbours}"
        )
    pts = voxel_downsample(pts, voxel_size)
    if pts.shape[0] < min_points:
        raise TooFewPointsError(
            f"{pts.shape[0]} points remain after {voxel_size * 1e3:g} mm voxel downsampling, "
            f"surface features need at least {min_points}: use a smaller voxel size"
        )
    idx, mask = _neighbourhoods(pts, radius, max_neighbours)
    keep = mask.sum(axis=1) >= min_neighbours
    if keep.sum() < max(min_points, 0.5 * pts.shape[0]):
        raise SparseCloudError(
            f"only {int(keep.sum())} of {pts.shape[0]} points have {min_neighbours} neighbours "
            f"within {radius * 1e3:g} mm: the cloud is too sparse for this radius"
        )
    idx, mask = idx[keep], mask[keep]
    centres = pts[keep]
    ps, qs, rs, ns = [], [], [], []
    for s in range(0, centres.shape[0], _CHUNK):
        sl = slice(s, s + _CHUNK)
        c, ci, cm = centres[sl], idx[sl], mask[sl]
        n, t1 = _pca_frames(pts, ci, cm)
        flip = np.einsum("ij,ij->i", n, cam - c) < 0
        n[flip] *= -1.0
        k1, k2, d1 = _quadric_curvatures(pts, c, ci, cm, n, t1, radius)
        d2 = np.cross(n, d1)
        ps.append(c)
        qs.append(frames_to_quaternions(d1, d2, n))
        rs.append(np.stack([k1, k2], axis=1))
        ns.append(n)
    return SurfaceFeatures(
        p=np.concatenate(ps), q=np.concatenate(qs), r=np.concatenate(rs), normals=np.concatenate(ns)
    )
