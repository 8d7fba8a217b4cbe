"""Soft collision model against the test cloud (paper eq. 7).

Penetration depth of a hand surface point x: with c its nearest cloud point and
n the normal there (oriented towards the camera, i.e. out of the object),

    depth(x) = max(0, -(x - c) . n)   if |x - c| <= max_distance, else 0,

so only points just behind the seen surface count (a single-view cloud says
nothing about what lies far behind it). Per link i,

    W_i = sum_{x on link i} (exp(beta * depth(x)) - 1),   beta = 100 per metre

(FACTS.md, Golem: exp(100 depth) - 1), and log W = -gamma sum_i W_i. The sum runs
over the hand's surface sample points against the cloud (one KD-tree query for
all points of all grasps), equivalent in spirit to the paper's sum over cloud
points against link volumes.

A support plane (the table the object stands on) can be added: a hand point
below it has depth (p0 - x) . n, with no distance cut-off, penalised with
plane_beta instead of beta. Why: as cloud points the table only stopped a
finger within max_distance of its surface, so the optimiser pushed grasps 2 cm
through it, where nothing counted any more, and the arm could then not reach
them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from rpgrip.host.threads import worker_threads
from rpgrip.planner.errors import EmptyCloudError, PlannerError
from rpgrip.planner.features import SurfaceFeatures
from rpgrip.planner.hand import HandModel

FloatArray = NDArray[np.float64]

DEFAULT_BETA = 100.0  # 1/m
DEFAULT_GAMMA = 1.0
# m: "just behind" the seen surface. Farther, a hand point may as well lie on the
# unseen side of the object: with 20 mm, the demonstrated envelopes and the rim
# pinch cost 38-143 nats on their own (kinaesthetically corrected) clouds, more
# than all their contact terms, so the planner put envelopes over the objects.
DEFAULT_MAX_DISTANCE = 0.01
# The support plane is solid, not a guess from one view: ten times as stiff
# (1 mm costs as much as 1 cm behind the seen surface).
DEFAULT_PLANE_BETA = 1000.0  # 1/m
DEFAULT_GRID_CELL = 0.003  # m, cell of the nearest-point grid of `depths_fast`
_BLOCK_POINTS = 8192  # hand points per block in `link_penalties_fast`
# KD-tree leaf size: the grids' ~10^5 nearest-point queries (one per cell) are
# 1.3x (fine grid) to 2x (coarse) faster with leaves of 64 than of 16 (the default).
_LEAFSIZE = 64
_COARSE_PAD = 0.1  # m, the coarse culling grid around the cloud (the palm reaches ~0.085)


_LinkPoints = tuple[int, FloatArray, FloatArray, float]  # link, points, centre, radius


class CollisionModelError(PlannerError):
    """The collision model cannot be built or evaluated with the given arguments."""


def unit_plane(
    plane: tuple[ArrayLike, ArrayLike], error: type[PlannerError]
) -> tuple[FloatArray, FloatArray]:
    """A support plane given as (a point on it, its normal) -> (point, unit normal);
    `error` if either is not finite or the normal is zero."""
    p0, n0 = (np.asarray(v, dtype=np.float64).reshape(3) for v in plane)
    norm = float(np.linalg.norm(n0))
    if not (np.isfinite(p0).all() and np.isfinite(n0).all() and norm > 0):
        raise error(f"the support plane must be finite, got {plane!r}")
    return p0, n0 / norm


class SoftCollisionModel:
    """Penetration penalties of hand points against one cloud (points, normals)."""

    def __init__(
        self,
        points: ArrayLike,
        normals: ArrayLike,
        *,
        beta: float = DEFAULT_BETA,
        gamma: float = DEFAULT_GAMMA,
        max_distance: float = DEFAULT_MAX_DISTANCE,
        plane: tuple[ArrayLike, ArrayLike] | None = None,
        plane_beta: float = DEFAULT_PLANE_BETA,
    ) -> None:
        p = np.asarray(points, dtype=np.float64)
        nrm = np.asarray(normals, dtype=np.float64)
        if p.size == 0:
            raise EmptyCloudError("the collision model needs a non-empty cloud")
        if p.ndim != 2 or p.shape[1] != 3 or nrm.shape != p.shape:
            raise CollisionModelError(
                f"points and normals must both be (N, 3), got {p.shape}, {nrm.shape}"
            )
        if not (np.isfinite(p).all() and np.isfinite(nrm).all()):
            raise CollisionModelError("points and normals must be finite")
        for name, v in (("beta", beta), ("gamma", gamma), ("max_distance", max_distance),
                        ("plane_beta", plane_beta)):  # fmt: skip
            if not (v > 0 and np.isfinite(v)):
                raise CollisionModelError(f"{name} must be positive and finite, got {v}")
        self.points = p
        self.normals = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        self.beta, self.gamma, self.max_distance = float(beta), float(gamma), float(max_distance)
        self.plane: tuple[FloatArray, FloatArray] | None = None
        self.plane_beta = float(plane_beta)
        if plane is not None:
            self.plane = unit_plane(plane, CollisionModelError)
        self._tree = cKDTree(p, leafsize=_LEAFSIZE)
        self.grid_cell = DEFAULT_GRID_CELL
        self._grid_cache: tuple[FloatArray, float, NDArray[np.intp]] | None = None
        self._coarse_cache: tuple[FloatArray, float, FloatArray] | None = None
        self._table_cache: (
            tuple[FloatArray, float, FloatArray, NDArray[np.int32], FloatArray] | None
        ) = None
        self._links_cache: tuple[HandModel, list[_LinkPoints]] | None = None

    @classmethod
    def from_features(cls, features: SurfaceFeatures, **kwargs: Any) -> SoftCollisionModel:
        return cls(features.p, features.normals, **kwargs)

    def depths(self, x: ArrayLike) -> FloatArray:
        """Penetration depths (...,) of points x (..., 3)."""
        xa = np.asarray(x, dtype=np.float64)
        flat = xa.reshape(-1, 3)
        dist, idx = self._tree.query(
            flat, k=1, distance_upper_bound=self.max_distance, workers=worker_threads()
        )
        hit = np.isfinite(dist)
        out = np.zeros(flat.shape[0])
        i = idx[hit]
        out[hit] = np.maximum(
            0.0, -np.einsum("ij,ij->i", flat[hit] - self.points[i], self.normals[i])
        )
        return out.reshape(xa.shape[:-1])

    def _grid(self) -> tuple[FloatArray, float, NDArray[np.intp]]:
        """Nearest cloud point per cell of a grid over the cloud's box grown by
        max_distance (-1 where none is within max_distance + a cell diagonal)."""
        if self._grid_cache is None:
            h = self.grid_cell
            lo = self.points.min(axis=0) - self.max_distance - h
            shape = np.ceil((self.points.max(axis=0) + self.max_distance + h - lo) / h).astype(int)
            axes = [lo[k] + h * (np.arange(shape[k]) + 0.5) for k in range(3)]
            centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            reach = self.max_distance + h * np.sqrt(3.0)
            # Only centres that the coarse grid's lower bound leaves within reach
            # are queried (the others have no point in reach: -1 either way); the
            # queries that find nothing were 60 % of the time, these are 70 % of them.
            clo, ch, lb = self._coarse()
            cc = np.floor((centres - clo) / ch).astype(np.intp)
            ask = ~((cc >= 0) & (cc < lb.shape)).all(axis=1)
            np.clip(cc, 0, np.asarray(lb.shape) - 1, out=cc)
            ask |= lb[cc[:, 0], cc[:, 1], cc[:, 2]] <= reach
            nn = np.full(centres.shape[0], -1, dtype=np.intp)
            dist, idx = self._tree.query(centres[ask], k=1, distance_upper_bound=reach)
            nn[ask] = np.where(np.isfinite(dist), idx, -1)
            nn = nn.reshape(*shape)
            self._grid_cache = (lo, h, nn)
        return self._grid_cache

    def _table(self) -> tuple[FloatArray, float, FloatArray, NDArray[np.int32], FloatArray]:
        """The grid of `_grid` for lookups in grid units (x' = (x - lo) / h, lo the
        corner of the grid with one empty layer around it): (lo, h, (max cell,
        strides) (2, 3) as floats, per flat cell the row (int32) of its nearest cloud
        point, the columns (6, N + 1): points in grid units and normals, a last
        entry "no point" (far away, so its distance test fails)). Why: the cell
        table is 4 bytes a cell (it stays in cache) and the rows are the cloud's,
        not a 48-byte row per cell; in grid units the hand points need no shift and
        scale; by columns, every step is a contiguous 1-D operation."""
        if self._table_cache is None:
            lo, h, nn = self._grid()
            padded = np.full(np.asarray(nn.shape) + 2, -1, dtype=np.intp)
            padded[1:-1, 1:-1, 1:-1] = nn
            n = self.points.shape[0]
            origin = lo - h
            cols = np.zeros((6, n + 1))
            cols[:3, :-1] = ((self.points - origin) * (1.0 / h)).T
            cols[3:, :-1] = self.normals.T
            cols[:3, -1] = 1e9  # "no point": never within max_distance
            flat = padded.reshape(-1)
            cell_row = np.where(flat >= 0, flat, n).astype(np.int32)
            shape = np.asarray(padded.shape, dtype=np.intp)
            strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.intp)
            idx = np.stack([shape - 1, strides]).astype(np.float64)
            self._table_cache = (origin, h, idx, cell_row, cols)
        return self._table_cache

    def _depths_grid(self, x: FloatArray) -> FloatArray:
        """`depths_fast` of points given in grid units (`_table`) by coordinate:
        x (3, ...) -> (...)."""
        _, h, idx, cell_row, cols = self._table()
        cell = np.zeros(x.shape[1:])
        for k in range(3):
            f = np.clip(x[k], 0.0, idx[0, k])  # outside: the empty layer
            np.floor(f, out=f)
            f *= idx[1, k]
            cell += f  # integers below 2^53: exact in any order
        # np.take, not fancy indexing: ~6x faster for gathers.
        t = np.take(cols, np.take(cell_row, cell.astype(np.intp)), axis=1)
        d = x - t[:3]
        dd = d[0] * d[0]
        dd += d[1] * d[1]
        dd += d[2] * d[2]
        dn = d[0] * t[3]
        dn += d[1] * t[4]
        dn += d[2] * t[5]
        dn *= -h
        np.maximum(dn, 0.0, out=dn)
        dn[dd > (self.max_distance / h) ** 2] = 0.0
        return np.asarray(dn)

    def depths_fast(self, x: ArrayLike) -> FloatArray:
        """`depths`, with the nearest cloud point looked up in a grid (cell
        `grid_cell`) instead of a KD-tree: c is then the nearest point of the
        cell's centre, at most a cell diagonal from the true nearest; the depth is
        still measured from x to c's tangent plane (on a smooth surface the two
        planes differ by ~ d^2 * curvature / 2, a few hundredths of a mm)."""
        origin, h = self._table()[:2]
        xa = np.asarray(x, dtype=np.float64)
        out = self._depths_grid(((xa.reshape(-1, 3) - origin) * (1.0 / h)).T)
        return out.reshape(xa.shape[:-1])

    def plane_depths(self, x: ArrayLike) -> FloatArray:
        """Depths (...,) of points x (..., 3) below the support plane (0 without one)."""
        xa = np.asarray(x, dtype=np.float64)
        if self.plane is None:
            return np.zeros(xa.shape[:-1])
        p0, n0 = self.plane
        return np.asarray(np.maximum(0.0, (p0 - xa) @ n0))

    def point_penalties(self, x: ArrayLike) -> FloatArray:
        """exp(beta depth) - 1 per point (...,), the cloud's and the plane's."""
        return np.asarray(
            np.expm1(self.beta * self.depths(x)) + np.expm1(self.plane_beta * self.plane_depths(x))
        )

    def link_penalties(self, hand: HandModel, link_poses_world: ArrayLike) -> FloatArray:
        """W_i per link: world link poses (..., L, 4, 4) -> (..., L)."""
        t = np.asarray(link_poses_world, dtype=np.float64)
        if t.shape[-3:] != (hand.n_links, 4, 4):
            raise CollisionModelError(
                f"link poses must be (..., {hand.n_links}, 4, 4), got {t.shape}"
            )
        pen = self.point_penalties(hand.world_points(t))  # (..., P)
        lead = pen.shape[:-1]
        flat = pen.reshape(-1, pen.shape[-1])
        b = flat.shape[0]
        rows = np.repeat(np.arange(b), flat.shape[1]) * hand.n_links + np.tile(hand.point_link, b)
        out = np.bincount(rows, weights=flat.ravel(), minlength=b * hand.n_links)
        return np.asarray(out.reshape(*lead, hand.n_links))

    def _coarse(self) -> tuple[FloatArray, float, FloatArray]:
        """A lower bound of the distance to the cloud per cell of a coarse grid."""
        if self._coarse_cache is None:
            h = 0.01
            pad = _COARSE_PAD  # beyond a link's reach: outside the grid nothing can touch
            lo = self.points.min(axis=0) - pad
            shape = np.ceil((self.points.max(axis=0) + pad - lo) / h).astype(int)
            axes = [lo[k] + h * (np.arange(shape[k]) + 0.5) for k in range(3)]
            centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            # Farther than pad (+ a cell diagonal) the bound is inf instead: links
            # reaching farther than pad are not culled (`link_penalties_fast`).
            dist, _ = self._tree.query(centres, k=1, distance_upper_bound=pad + h * np.sqrt(3.0))
            self._coarse_cache = (lo, h, (dist - 0.5 * h * np.sqrt(3.0)).reshape(*shape))
        return self._coarse_cache

    def _link_points(self, hand: HandModel) -> list[_LinkPoints]:
        """Per link with surface points: (index, points (P,3), box centre, bounding
        radius about the centre), for the last hand used (not recomputed per step)."""
        if self._links_cache is None or self._links_cache[0] is not hand:
            rows = []
            for li in range(hand.n_links):
                pts = np.ascontiguousarray(hand.points[hand.point_link == li])
                if pts.size:
                    c = hand.centres[li]
                    rad = float(np.linalg.norm(np.abs(pts - c), axis=1).max())
                    rows.append((li, pts, c, rad))
            self._links_cache = (hand, rows)
        return self._links_cache[1]

    def link_penalties_fast(self, hand: HandModel, link_poses_world: ArrayLike) -> FloatArray:
        """`link_penalties` with `depths_fast`: only links whose bounding sphere
        comes within max_distance of the cloud are evaluated (the others have no
        point in range, so W_i = 0 exactly); points per link by one batched matmul."""
        t = np.asarray(link_poses_world, dtype=np.float64)
        nl = hand.n_links
        if t.shape[-3:] != (nl, 4, 4):
            raise CollisionModelError(f"link poses must be (..., {nl}, 4, 4), got {t.shape}")
        flat = t.reshape(-1, nl, 4, 4)
        out = np.zeros(flat.shape[:2])
        lo, h, lb = self._coarse()
        origin, h_g = self._table()[:2]
        shape = np.asarray(lb.shape)
        for li, pts, c, rad in self._link_points(hand):
            tl = flat[:, li]
            cw = np.einsum("bij,j->bi", tl[:, :3, :3], c) + tl[:, :3, 3]
            cell = np.floor((cw - lo) / h).astype(np.intp)
            if rad + self.max_distance <= _COARSE_PAD:
                inside = ((cell >= 0) & (cell < shape)).all(axis=1)
                cc = np.clip(cell, 0, shape - 1)
                near = inside & (lb[cc[:, 0], cc[:, 1], cc[:, 2]] <= rad + self.max_distance)
            else:  # a link larger than the grid's margin: no culling
                near = np.ones(flat.shape[0], dtype=bool)
            if self.plane is not None:  # the plane has no distance cut-off
                near |= (cw - self.plane[0]) @ self.plane[1] < rad
            rows = np.flatnonzero(near)
            if not rows.size:
                continue
            # In blocks of ~8k points: the temporaries stay in cache (2.5x faster
            # than one pass over all samples' points, 1.25x faster than 32k).
            step = max(1, _BLOCK_POINTS // pts.shape[0])
            # The link's points in grid units, homogeneous: (4, P).
            pg = np.vstack([pts.T * (1.0 / h_g), np.ones((1, pts.shape[0]))])
            for s in range(0, rows.size, step):
                sel = tl[rows[s : s + step]]
                # x' = R p / h + (t - lo) / h for every point p of the link: one 2-D
                # matmul (rows * 3, 4) x (4, P) (a batched (P,3)x(3,3) matmul is 5x
                # slower), read as (3, rows, P).
                m = np.empty((sel.shape[0], 3, 4))
                m[:, :, :3] = sel[:, :3, :3]
                m[:, :, 3] = (sel[:, :3, 3] - origin) * (1.0 / h_g)
                x = (m.reshape(-1, 4) @ pg).reshape(sel.shape[0], 3, -1)
                d = self._depths_grid(np.moveaxis(x, 1, 0))
                pen = np.expm1(self.beta * d)
                if self.plane is not None:
                    # Depth below the plane of x = origin + h x' (grid units back to m).
                    p0, n0 = self.plane
                    below = float((p0 - origin) @ n0) - h_g * np.einsum("k,rkp->rp", n0, x)
                    pen += np.expm1(self.plane_beta * np.maximum(below, 0.0))
                out[rows[s : s + step], li] = pen.sum(axis=1)
        return out.reshape(t.shape[:-2])

    def log_likelihood(self, hand: HandModel, link_poses_world: ArrayLike) -> FloatArray:
        """log W(h_w, h_c) = -gamma sum_i W_i: link poses (..., L, 4, 4) -> (...)."""
        return np.asarray(-self.gamma * self.link_penalties(hand, link_poses_world).sum(axis=-1))
