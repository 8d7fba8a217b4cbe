"""Will closing the fingers take the object? The enclosure depth of a hand pose.

The planner's objective (eq. 6) scores a grasp at its closed posture h_c. The
hand cannot be put there: it arrives open and the tendons close the fingers
until they touch, so where they touch depends on how deep the object sits
between the open fingers. A fingertip placed level with an object's top scores
like a fingertip pressed on its side (both are "a surface at the tip"), but when
the fingers close over the top they squeeze the object out of the hand instead
of taking it.

The enclosure depth of a wrist pose h_w is how far the open fingertips reach
past the middle of the object part between the fingers, along the approach
(palm +z):

    depth = reach - (z_near + z_far) / 2

over the cloud points inside the cylinder of the finger bases (radius: the palm
radius): z_near is the nearest of them; z_far the deepest, but at least where
the approach axis meets the support plane (an object rests on it; a single view
sees little of its lower half) or, if the axis does not meet the plane, the
nearest point plus the part's width (its unseen back taken to be as deep as the
part is wide). -inf where no point lies between the fingers.

A trained grasp keeps the enclosure depth of its demonstration (`TrainedGrasp.
enclosure`); a planned grasp must reach at least as deep, less a tolerance
(`generate_grasps`). The rule is learned, not fixed: a rim pinch (thumb inside a
mug) holds with the fingertips far above the object's middle, an envelope only
with them past it.

Getting there: the open hand comes in along its axis (the straight line from the
pre-grasp), so each open finger sweeps a prism, its cross-section (the link
boxes' thickness and width at the grasp's RP setting) from behind the palm to the
fingertip. A cloud point inside a finger's prism is hit on the approach; the
sweep intrusion is how far the deepest such point lies behind the finger's pad
face, towards its back (0: none; the link thickness: right through). Cut less
than half its thickness, a finger is pushed aside and slides down the object's
side (the four-bar's backstop yields); deeper, it lands on the object and pushes
it away before the grip. A planned grasp may intrude at most `max_intrusion`
(half the link thickness).

A finger inside the object's outline: a rim or wall pinch puts the thumb into
a cup, and its contact models then relate it to an inner wall. Seen by those
models alone, the far face of any solid object is an "inner wall" too, so such
a grasp matches a brick with the thumb beside it, where it is a pinch at the
gap and depth of a thin wall (the mug rim pinch, placed by ground truth, held
none of the test set's 60 object-poses). A finger is inside when its open
fingertip, seen along the approach, lies at least `inside_margin` within the
outline of the seen points (their convex hull in the plane across the
approach); a finger that was inside in its demonstration (`TrainedGrasp.
inside`) must be inside in a planned grasp (`inside`). On a solid object such a
finger comes down on top of it, which the sweep rule below refuses.

And the open hand must end above the support: its clearance is the height of
its lowest point (any link box) over the support plane. The planner scores the
closed posture, whose fingertips curl up; the open fingers are straight and
longer, so a pose whose closed hand clears the table may sink the open one into
it, and the arm must then raise the grasp, which closes the fingers above a flat
object. A planned grasp keeps at least `min_clearance`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.finger_kinematics import finger_link_poses
from rpgrip.host.spec import DEFAULT_SPEC, N_FINGERS, N_JOINTS, N_RP, GripperSpec
from rpgrip.planner.collision_model import unit_plane
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.hand import HandModel

FloatArray = NDArray[np.float64]

DEFAULT_VOXEL = 0.006  # m: the cloud is thinned to one point per cell for the check
MAX_POINTS = 500  # the cell doubles until at most this many points are left (speed)
DEFAULT_TOLERANCE = 0.002  # m a planned grasp may sit shallower than its demonstration
# The open hand's least clearance over the support (m): the arm's collision
# margin (5 mm) and 1 mm for the support plane estimated from the cloud.
DEFAULT_CLEARANCE = 0.006
_CHUNK_POINTS = 2_000_000  # poses x points per numpy block (memory bound)
# m: a fingertip this far inside the outline is inside. The taught rim and wall
# pinches have the thumb 27-32 mm in; the envelopes' fingertips are 1-9 mm
# outside, and up to 8 mm in once the kinaesthetic optimisation has moved them.
DEFAULT_INSIDE_MARGIN = 0.010
_OUTLINE_DIRECTIONS = np.stack(
    [np.cos(np.arange(32) * np.pi / 16), np.sin(np.arange(32) * np.pi / 16)], axis=1
)  # (K, 2): the outline is sampled every 11.25 deg


class EnclosureError(PlannerError):
    """The enclosure check cannot be built (empty or non-finite cloud, bad plane)."""


def open_reach(spec: GripperSpec = DEFAULT_SPEC) -> float:
    """How far the open fingertips (flexion joints at zero) reach along palm +z (m)."""
    hand = HandModel.from_spec(spec)
    poses = hand.link_poses(np.zeros(N_JOINTS))
    tips = [
        poses[hand.link_index(f"f{m}_l4")] @ np.array([0.0, 0.0, spec.link_lengths[-1], 1.0])
        for m in range(N_FINGERS)
    ]
    return float(max(t[2] for t in tips))


class EnclosureCheck:
    """Enclosure depths of wrist poses against one object cloud (see the module)."""

    def __init__(
        self,
        cloud: ArrayLike,
        *,
        plane: tuple[ArrayLike, ArrayLike] | None = None,
        spec: GripperSpec = DEFAULT_SPEC,
        voxel: float = DEFAULT_VOXEL,
    ) -> None:
        pts = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
        if pts.shape[0] == 0:
            raise EnclosureError("the enclosure check needs a non-empty cloud")
        if not np.isfinite(pts).all():
            raise EnclosureError("the cloud must be finite")
        if not voxel > 0:
            raise EnclosureError(f"voxel must be positive, got {voxel}")
        while True:
            cells = np.floor(pts / voxel).astype(np.int64)
            _, first = np.unique(cells, axis=0, return_index=True)
            if first.size <= MAX_POINTS:
                break
            voxel *= 2.0
        self.points = pts[np.sort(first)]
        self.plane: tuple[FloatArray, FloatArray] | None = None
        if plane is not None:
            self.plane = unit_plane(plane, EnclosureError)
        self.spec = spec
        self.reach = open_reach(spec)
        self.radius = float(spec.palm_radius)
        self.half_section = 0.5 * np.array([spec.body.link_thickness, spec.body.link_width])
        self.max_intrusion = 0.5 * float(spec.body.link_thickness)
        self.min_clearance = DEFAULT_CLEARANCE
        self.inside_margin = DEFAULT_INSIDE_MARGIN
        self.hand = HandModel.from_spec(spec)

    def depth(self, h_w: ArrayLike) -> FloatArray:
        """Enclosure depth (m) of wrist poses h_w (..., 4, 4) -> (...)."""
        hw = np.asarray(h_w, dtype=np.float64)
        lead = hw.shape[:-2]
        hw = hw.reshape(-1, 4, 4)
        out = np.empty(hw.shape[0])
        step = max(1, _CHUNK_POINTS // self.points.shape[0])
        for s in range(0, hw.shape[0], step):
            out[s : s + step] = self._depth(hw[s : s + step])
        return out.reshape(lead)

    def between(self, h_w: ArrayLike) -> NDArray[np.bool_]:
        """Whether some seen point lies between the open fingers (in the cylinder of
        the finger bases, short of the fingertips) at wrist poses h_w (..., 4, 4)."""
        hw = np.asarray(h_w, dtype=np.float64)
        lead = hw.shape[:-2]
        hw = hw.reshape(-1, 4, 4)
        out = np.empty(hw.shape[0], dtype=bool)
        step = max(1, _CHUNK_POINTS // self.points.shape[0])
        for s in range(0, hw.shape[0], step):
            local = self._local(hw[s : s + step])
            x, y, z = local[..., 0], local[..., 1], local[..., 2]
            inside = (x * x + y * y <= self.radius**2) & (z > 0.0) & (z < self.reach)
            out[s : s + step] = inside.any(axis=1)
        return out.reshape(lead)

    def intrusion(self, h_w: ArrayLike, h_c: ArrayLike) -> FloatArray:
        """Sweep intrusion (m, >= 0) of the open hand coming in along its axis to
        wrist poses h_w (..., 4, 4) at the RP setting of h_c (..., 14) -> (...)."""
        hw = np.asarray(h_w, dtype=np.float64)
        lead = hw.shape[:-2]
        hw = hw.reshape(-1, 4, 4)
        hc = np.broadcast_to(np.asarray(h_c, dtype=np.float64), (*lead, N_JOINTS))
        hc = hc.reshape(-1, N_JOINTS)
        out = np.empty(hw.shape[0])
        step = max(1, _CHUNK_POINTS // (N_FINGERS * self.points.shape[0]))
        for s in range(0, hw.shape[0], step):
            out[s : s + step] = self._intrusion(hw[s : s + step], hc[s : s + step])
        return out.reshape(lead)

    def clearance(self, h_w: ArrayLike, h_c: ArrayLike) -> FloatArray:
        """Height (m) of the open hand's lowest point over the support plane at
        wrist poses h_w (..., 4, 4) and the RP setting of h_c (..., 14) -> (...);
        +inf without a plane."""
        hw = np.asarray(h_w, dtype=np.float64)
        lead = hw.shape[:-2]
        if self.plane is None:
            return np.full(lead, np.inf)
        hc = np.broadcast_to(np.asarray(h_c, dtype=np.float64), (*lead, N_JOINTS))
        open_hc = np.zeros(hc.shape)
        open_hc[..., :N_RP] = hc[..., :N_RP]
        links = hw[..., None, :, :] @ self.hand.link_poses(open_hc)  # (..., L, 4, 4)
        p0, n0 = self.plane
        axes = np.einsum("...ji,j->...i", links[..., :3, :3], n0)  # the normal in link frames
        lowest = (
            links[..., :3, 3] @ n0
            + np.einsum("...li,li->...l", axes, self.hand.centres)
            - np.einsum("...li,li->...l", np.abs(axes), self.hand.half_extents)
        )
        return np.asarray(lowest.min(axis=-1) - float(p0 @ n0))

    def inside_depth(self, h_w: ArrayLike, h_c: ArrayLike) -> FloatArray:
        """How far (m) each open fingertip lies inside the seen points' outline,
        seen along the approach (< 0: outside), at wrist poses h_w (..., 4, 4)
        and the RP setting of h_c (..., 14) -> (..., N_FINGERS)."""
        hw = np.asarray(h_w, dtype=np.float64)
        lead = hw.shape[:-2]
        hw = hw.reshape(-1, 4, 4)
        hc = np.broadcast_to(np.asarray(h_c, dtype=np.float64), (*lead, N_JOINTS))
        hc = hc.reshape(-1, N_JOINTS)
        out = np.empty((hw.shape[0], N_FINGERS))
        step = max(1, _CHUNK_POINTS // (len(_OUTLINE_DIRECTIONS) * self.points.shape[0]))
        for s in range(0, hw.shape[0], step):
            out[s : s + step] = self._inside_depth(hw[s : s + step], hc[s : s + step])
        return out.reshape(*lead, N_FINGERS)

    def inside(self, h_w: ArrayLike, h_c: ArrayLike) -> NDArray[np.bool_]:
        """Whether each open fingertip is at least `inside_margin` inside the
        outline (`inside_depth`) -> (..., N_FINGERS)."""
        return np.asarray(self.inside_depth(h_w, h_c) >= self.inside_margin)

    def _inside_depth(self, hw: FloatArray, hc: FloatArray) -> FloatArray:
        # The outline's support function h(u) = max_j p_j . u, sampled over
        # directions u: a tip t lies min_u (h(u) - t . u) inside the points'
        # convex outline (negative: outside, by at least that much).
        support = (self._local(hw)[..., :2] @ _OUTLINE_DIRECTIONS.T).max(axis=1)  # (n, K)
        open_hc = np.zeros_like(hc)
        open_hc[:, :N_RP] = hc[:, :N_RP]
        out = np.empty((hw.shape[0], N_FINGERS))
        for m in range(N_FINGERS):
            tip_link = finger_link_poses(m, open_hc, self.spec)[:, -1]  # (n, 4, 4) palm_T_l4
            tip = tip_link[:, :2, 3] + tip_link[:, :2, 2] * self.spec.link_lengths[-1]
            out[:, m] = (support - tip @ _OUTLINE_DIRECTIONS.T).min(axis=1)
        return out

    def _intrusion(self, hw: FloatArray, hc: FloatArray) -> FloatArray:
        local = self._local(hw)
        open_hc = np.zeros_like(hc)
        open_hc[:, :N_RP] = hc[:, :N_RP]
        worst = np.zeros(hw.shape[0])
        for m in range(N_FINGERS):
            base = finger_link_poses(m, open_hc, self.spec)[:, 0]  # (n, 4, 4) palm_T_base
            rel = local - base[:, None, :3, 3]
            xs = np.einsum("nmi,ni->nm", rel, base[:, :3, 0])  # pad-to-back
            ys = np.einsum("nmi,ni->nm", rel, base[:, :3, 1])  # across the finger
            zs = np.einsum("nmi,ni->nm", rel, base[:, :3, 2])  # along it, open
            hit = (np.abs(xs) <= self.half_section[0]) & (np.abs(ys) <= self.half_section[1])
            hit &= zs < self.reach
            cut = np.where(hit, self.half_section[0] - xs, 0.0)  # behind the pad face (+x)
            worst = np.maximum(worst, cut.max(axis=1))
        return worst

    def _local(self, hw: FloatArray) -> FloatArray:
        """The points in each palm frame (n, M, 3): R^T (p - t) = p R - t R (rows)."""
        rot, t = hw[:, :3, :3], hw[:, :3, 3]
        return np.asarray(self.points @ rot - np.einsum("ni,nij->nj", t, rot)[:, None, :])

    def _depth(self, hw: FloatArray) -> FloatArray:
        rot, t = hw[:, :3, :3], hw[:, :3, 3]
        local = self._local(hw)
        x, y, z = local[..., 0], local[..., 1], local[..., 2]
        inside = (x * x + y * y <= self.radius**2) & (z > 0.0)
        any_inside = inside.any(axis=1)
        z_near = np.where(inside, z, np.inf).min(axis=1)
        z_far = np.where(inside, z, -np.inf).max(axis=1)
        width = np.maximum(
            np.where(inside, x, -np.inf).max(axis=1) - np.where(inside, x, np.inf).min(axis=1),
            np.where(inside, y, -np.inf).max(axis=1) - np.where(inside, y, np.inf).min(axis=1),
        )
        with np.errstate(invalid="ignore"):
            back = z_near + width
        if self.plane is not None:
            p0, n0 = self.plane
            axis = rot[:, :, 2]
            down = axis @ n0  # < 0: the approach heads into the support
            with np.errstate(divide="ignore", invalid="ignore"):
                hit = np.where(down < -1e-6, ((p0 - t) @ n0) / down, np.inf)
            back = np.minimum(back, hit)
        with np.errstate(invalid="ignore"):
            mid = 0.5 * (z_near + np.maximum(z_far, back))
            return np.where(any_inside, self.reach - mid, -np.inf)


def demonstration_inside(
    cloud: ArrayLike,
    h_w: ArrayLike,
    h_c: ArrayLike,
    *,
    spec: GripperSpec = DEFAULT_SPEC,
) -> tuple[int, ...]:
    """The fingers whose open fingertip lay inside the object's outline in a
    demonstration (wrist pose h_w, RP setting of h_c) on its own cloud."""
    flags = EnclosureCheck(cloud, spec=spec).inside(h_w, h_c)
    return tuple(int(m) for m in np.flatnonzero(flags))


def demonstration_enclosure(
    cloud: ArrayLike,
    h_w: ArrayLike,
    *,
    plane: tuple[ArrayLike, ArrayLike] | None = None,
    spec: GripperSpec = DEFAULT_SPEC,
) -> float | None:
    """The enclosure depth of a demonstrated wrist pose on its own cloud; None if
    no point lay between the fingers (the grasp then sets no depth rule)."""
    d = float(EnclosureCheck(cloud, plane=plane, spec=spec).depth(h_w))
    return d if np.isfinite(d) else None


__all__ = [
    "DEFAULT_CLEARANCE",
    "DEFAULT_TOLERANCE",
    "EnclosureCheck",
    "EnclosureError",
    "demonstration_enclosure",
    "demonstration_inside",
    "open_reach",
]
