"""Surface features (planner/features.py) and cloud files (planner/pointcloud.py)."""

from __future__ import annotations

import numpy as np
import pytest

from rpgrip.host.errors import RpgripError
from rpgrip.planner.errors import (
    CloudError,
    CloudFileError,
    EmptyCloudError,
    FeaturesFileError,
    NonFiniteCloudError,
    SparseCloudError,
    TooFewPointsError,
)
from rpgrip.planner.features import SurfaceFeatures, compute_features
from rpgrip.planner.pointcloud import load_cloud, save_cloud

R = 0.05


def _sphere_cap(rng: np.random.Generator, n: int = 20000) -> np.ndarray:
    x = rng.normal(size=(n, 3))
    pts = R * x / np.linalg.norm(x, axis=1, keepdims=True)
    return pts[pts[:, 2] > 0]  # the half a camera on +z sees


def _half_cylinder(rng: np.random.Generator, n: int = 20000) -> np.ndarray:
    th = rng.uniform(-np.pi / 2, np.pi / 2, n)
    z = rng.uniform(-0.1, 0.1, n)
    return np.c_[R * np.cos(th), R * np.sin(th), z]


def _check_frames(f: SurfaceFeatures) -> None:
    assert np.allclose(np.linalg.norm(f.q, axis=1), 1.0, atol=1e-9)
    assert (f.q[:, 3] >= 0).all()
    m = f.frames()
    assert np.allclose(np.linalg.det(m), 1.0, atol=1e-9)
    assert np.allclose(np.einsum("nji,njk->nik", m, m), np.eye(3), atol=1e-9)
    assert np.allclose(m[:, :, 2], f.normals, atol=1e-9)
    assert (f.r[:, 0] >= f.r[:, 1]).all()


def test_sphere_curvatures_and_normals_towards_camera() -> None:
    rng = np.random.default_rng(1)
    cam = np.array([0.0, 0.0, 1.0])
    f = compute_features(_sphere_cap(rng), cam)
    _check_frames(f)
    assert (np.einsum("ij,ij->i", f.normals, cam - f.p) > 0).all()
    inner = f.p[:, 2] > 0.02  # away from the cut rim
    assert np.allclose(f.r[inner], 1.0 / R, rtol=0.05)
    # outward normals on a sphere: n = p / |p|
    radial = f.p[inner] / np.linalg.norm(f.p[inner], axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", f.normals[inner], radial).min() > 0.99


def test_cylinder_curvatures_and_axis_direction() -> None:
    rng = np.random.default_rng(2)
    f = compute_features(_half_cylinder(rng), [1.0, 0.0, 0.0])
    _check_frames(f)
    inner = (np.abs(f.p[:, 2]) < 0.08) & (f.p[:, 0] > 0.01)
    assert np.allclose(f.k1[inner], 1.0 / R, rtol=0.05)
    assert np.abs(f.k2[inner]).max() < 0.1 * (1.0 / R)
    d2 = f.frames()[inner][:, :, 1]  # direction of k2: along the axis z
    assert np.abs(d2[:, 2]).min() > 0.98


def test_plane_is_flat_and_faces_camera() -> None:
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-0.1, 0.1, (10000, 2)), 1e-4 * rng.normal(size=10000)]
    f = compute_features(pts, [0.0, 0.0, -1.0])
    _check_frames(f)
    assert (f.normals[:, 2] < -0.95).all()
    assert np.median(np.abs(f.r)) < 1.0  # 1/m: a radius of curvature above 1 m


def test_voxel_downsampling_reduces_points() -> None:
    rng = np.random.default_rng(4)
    pts = _sphere_cap(rng, 40000)
    coarse = compute_features(pts, [0, 0, 1.0], voxel_size=0.005)
    fine = compute_features(pts, [0, 0, 1.0], voxel_size=0.002)
    assert len(coarse) < len(fine) < len(pts)


def test_read_only_cloud_gives_the_same_features() -> None:
    pts = _sphere_cap(np.random.default_rng(5), 20000)
    frozen = pts.copy()
    frozen.setflags(write=False)
    a = compute_features(pts, [0, 0, 1.0])
    b = compute_features(frozen, [0, 0, 1.0])
    assert np.array_equal(a.p, b.p) and np.array_equal(a.q, b.q) and np.array_equal(a.r, b.r)
    assert np.array_equal(frozen, pts)  # the caller's array is untouched


@pytest.mark.parametrize(
    ("points", "error"),
    [
        (np.zeros((0, 3)), EmptyCloudError),
        ([], EmptyCloudError),
        (np.full((100, 3), np.nan), NonFiniteCloudError),
        (np.r_[np.zeros((99, 3)), [[np.inf, 0, 0]]], NonFiniteCloudError),
        (np.random.default_rng(0).uniform(size=(5, 3)), TooFewPointsError),
        (np.zeros((100, 3)), TooFewPointsError),  # all in one voxel
        (np.zeros((100, 2)), CloudError),
        ("not a cloud", CloudError),
        (np.random.default_rng(0).uniform(-1, 1, (500, 3)), SparseCloudError),
    ],
)
def test_bad_clouds_raise_typed_errors(points: object, error: type[Exception]) -> None:
    with pytest.raises(error) as info:
        compute_features(points, [0, 0, 1.0])  # type: ignore[arg-type]
    assert isinstance(info.value, RpgripError)


def test_bad_camera_raises() -> None:
    pts = _sphere_cap(np.random.default_rng(5), 5000)
    with pytest.raises(CloudError):
        compute_features(pts, [0, np.nan, 1.0])
    with pytest.raises(CloudError):
        compute_features(pts, [0, 1.0])


def test_features_save_load_roundtrip(tmp_path) -> None:
    f = compute_features(_sphere_cap(np.random.default_rng(6), 5000), [0, 0, 1.0])
    f.save(tmp_path / "f.npz")
    g = SurfaceFeatures.load(tmp_path / "f.npz")
    for k in ("p", "q", "r", "normals"):
        assert np.array_equal(getattr(f, k), getattr(g, k))
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(FeaturesFileError):
        SurfaceFeatures.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "v9.npz", format=np.array("rpgrip.surface_features"), version=9)
    with pytest.raises(FeaturesFileError, match="version 9"):
        SurfaceFeatures.load(tmp_path / "v9.npz")
    with pytest.raises(FeaturesFileError):
        SurfaceFeatures.load(tmp_path / "missing.npz")


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_cloud_files_roundtrip(tmp_path, suffix: str) -> None:
    pts = np.random.default_rng(7).uniform(size=(200, 3))
    save_cloud(tmp_path / f"c{suffix}", pts)
    assert np.allclose(load_cloud(tmp_path / f"c{suffix}"), pts)


def test_cloud_file_errors(tmp_path) -> None:
    with pytest.raises(CloudFileError, match="no such"):
        load_cloud(tmp_path / "missing.ply")
    with pytest.raises(CloudFileError, match="format"):
        load_cloud(tmp_path / "c.xyz")
    (tmp_path / "bad.ply").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CloudFileError):
        load_cloud(tmp_path / "bad.ply")
    with pytest.raises(NonFiniteCloudError):
        save_cloud(tmp_path / "nan.ply", np.full((3, 3), np.nan))
