"""Gripper link geometry for the planner, in the palm (wrist) frame.

Links, in this order (L = 16): the palm, then for fingers 0..2 the links 0..4
(base, proximal .. distal) of `rpgrip.host.finger_kinematics`. Every link is a box
in its own frame:

- finger link k of length L_k: z in [0, L_k] (the frame sits at the joint that
  moves it, +z along the link), x in +-thickness/2 (+x is the pad side, towards the
  palm axis), y in +-width/2 (`BodySpec.link_width`, `link_thickness`);
- the palm: the disc of radius `palm_body_radius` behind the palm plane,
  approximated by the square box |x|, |y| <= radius, z in [-palm_thickness, 0].

Link poses come from h_c (..., 14) batched; world poses from a wrist pose h_w
(..., 4, 4), the palm frame in the world. Surface sample points (for the soft
collision model) are grids on the box faces, in link frames, flattened with the
index of their link.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.finger_kinematics import finger_link_poses
from rpgrip.host.spec import DEFAULT_SPEC, N_FINGERS, N_FLEXION, N_JOINTS, GripperSpec
from rpgrip.planner.errors import PlannerError

FloatArray = NDArray[np.float64]

DEFAULT_POINT_SPACING = 0.004  # m, between surface sample points of a link box


class HandError(PlannerError):
    """Hand geometry cannot be computed for the given arguments (shape of h_c, h_w)."""


@dataclass(frozen=True)
class HandModel:
    """Boxes of the L links: names (L,), centres (L,3) and half extents (L,3) in
    link frames; surface points (P,3) in link frames with their link index (P,)."""

    spec: GripperSpec
    names: tuple[str, ...]
    centres: FloatArray
    half_extents: FloatArray
    points: FloatArray
    point_link: NDArray[np.intp]

    @classmethod
    def from_spec(
        cls, spec: GripperSpec = DEFAULT_SPEC, point_spacing: float = DEFAULT_POINT_SPACING
    ) -> HandModel:
        if not (point_spacing > 0 and np.isfinite(point_spacing)):
            raise HandError(f"point spacing must be positive, got {point_spacing}")
        b = spec.body
        names = ["palm"]
        centres = [[0.0, 0.0, -0.5 * b.palm_thickness]]
        halves = [[b.palm_body_radius, b.palm_body_radius, 0.5 * b.palm_thickness]]
        for m in range(N_FINGERS):
            for k in range(N_FLEXION + 1):
                names.append(f"f{m}_base" if k == 0 else f"f{m}_l{k}")
                ln = spec.link_lengths[k]
                centres.append([0.0, 0.0, 0.5 * ln])
                halves.append([0.5 * b.link_thickness, 0.5 * b.link_width, 0.5 * ln])
        c = np.asarray(centres, dtype=np.float64)
        h = np.asarray(halves, dtype=np.float64)
        pts, owner = [], []
        for i in range(len(names)):
            p = box_surface_points(c[i], h[i], point_spacing)
            pts.append(p)
            owner.append(np.full(p.shape[0], i, dtype=np.intp))
        return cls(spec, tuple(names), c, h, np.concatenate(pts), np.concatenate(owner))

    @property
    def n_links(self) -> int:
        return len(self.names)

    def link_index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise HandError(f"no link {name!r}; links are {', '.join(self.names)}") from None

    def finger_sums(self, per_link: ArrayLike) -> FloatArray:
        """(..., L) values per link in this model's order -> (..., N_FINGERS) their
        sums over each finger's links (the palm counts for none)."""
        v = np.asarray(per_link, dtype=np.float64)
        if v.shape[-1:] != (self.n_links,):
            raise HandError(f"need a last axis of {self.n_links} links, got {v.shape}")
        per = N_FLEXION + 1
        fingers = v[..., 1 : 1 + N_FINGERS * per].reshape(*v.shape[:-1], N_FINGERS, per)
        return np.asarray(fingers.sum(axis=-1))

    def link_poses(self, h_c: ArrayLike) -> FloatArray:
        """palm_T_link for all links: h_c (..., 14) -> (..., L, 4, 4)."""
        hc = np.asarray(h_c, dtype=np.float64)
        if hc.shape[-1:] != (N_JOINTS,) or not np.isfinite(hc).all():
            raise HandError(f"h_c must be finite with last axis {N_JOINTS}, got {hc.shape}")
        lead = hc.shape[:-1]
        out = np.empty((*lead, self.n_links, 4, 4))
        out[..., 0, :, :] = np.eye(4)
        for m in range(N_FINGERS):
            s = 1 + m * (N_FLEXION + 1)
            out[..., s : s + N_FLEXION + 1, :, :] = finger_link_poses(m, hc, self.spec)
        return out

    def world_link_poses(self, h_w: ArrayLike, h_c: ArrayLike) -> FloatArray:
        """world_T_link: h_w (..., 4, 4) palm pose in the world, h_c (..., 14) ->
        (..., L, 4, 4) (leading axes broadcast)."""
        hw = np.asarray(h_w, dtype=np.float64)
        if hw.shape[-2:] != (4, 4) or not np.isfinite(hw).all():
            raise HandError(f"h_w must be finite (..., 4, 4), got {hw.shape}")
        return np.asarray(hw[..., None, :, :] @ self.link_poses(h_c))

    def world_points(self, link_poses_world: ArrayLike) -> FloatArray:
        """Surface points in the world: link poses (..., L, 4, 4) -> (..., P, 3)."""
        t = np.asarray(link_poses_world, dtype=np.float64)[..., self.point_link, :, :]
        return np.asarray(
            np.einsum("...pij,pj->...pi", t[..., :3, :3], self.points) + t[..., :3, 3]
        )

    def signed_distance(self, link_poses_world: ArrayLike, x: ArrayLike) -> FloatArray:
        """Signed distance (negative inside) of points x (..., N, 3) to every link
        box: link poses (..., L, 4, 4) -> (..., L, N)."""
        t = np.asarray(link_poses_world, dtype=np.float64)
        pts = np.asarray(x, dtype=np.float64)
        rel = pts[..., None, :, :] - t[..., :, None, :3, 3]  # (..., L, N, 3)
        local = np.einsum("...lji,...lnj->...lni", t[..., :3, :3], rel)
        return box_signed_distance(local, self.centres[:, None, :], self.half_extents[:, None, :])


def box_signed_distance(local: FloatArray, centre: ArrayLike, half: ArrayLike) -> FloatArray:
    """Signed distance of points (box frame, (..., 3)) to boxes (centre, half extents)."""
    q = np.abs(local - np.asarray(centre)) - np.asarray(half)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return np.asarray(outside + inside)


def box_surface_points(centre: FloatArray, half: FloatArray, spacing: float) -> FloatArray:
    """Grid points on the six faces of a box (centre (3,), half extents (3,))."""
    out = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        nu = max(2, int(np.ceil(2 * half[u] / spacing)) + 1)
        nv = max(2, int(np.ceil(2 * half[v] / spacing)) + 1)
        gu, gv = np.meshgrid(
            np.linspace(-half[u], half[u], nu), np.linspace(-half[v], half[v], nv), indexing="ij"
        )
        for sign in (-1.0, 1.0):
            p = np.zeros((gu.size, 3))
            p[:, u], p[:, v], p[:, axis] = gu.ravel(), gv.ravel(), sign * half[axis]
            out.append(p)
    pts = np.unique(np.round(np.concatenate(out), 12), axis=0)
    return np.asarray(pts + centre)
