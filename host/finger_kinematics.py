"""Finger forward kinematics in the palm frame, batched with numpy.

Conventions are those of `rpgrip.host.spec`: finger m's base sits on the palm
circle at angle 120 m degrees; its frame has +z along the straight finger and +x
pointing at the palm axis, so positive flexion (about +y) closes the finger. The
RP joint turns the whole finger about +z. Link k's frame sits at the joint
that moves it: link 0 (the finger base) at the palm, link k >= 1 at flexion
joint k, which is at the far end of link k - 1.

This is the light model used by calibration; the URDF and Pinocchio model of
arm + gripper must agree with it (a test checks that once both exist).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from rpgrip.host.spec import (
    DEFAULT_SPEC,
    N_FLEXION,
    GripperSpec,
    flexion_index,
    rp_direction,
    rp_index,
)


def finger_link_poses(finger: int, h_c: np.ndarray, spec: GripperSpec = DEFAULT_SPEC) -> np.ndarray:
    """palmMlink for links 0..4 of `finger`: h_c (..., 14) -> (..., 5, 4, 4).

    All flexion joints turn about the same axis (+y of the finger base), so link
    k's rotation is the base's times rot_y of the summed angles theta_1..k, and
    joint k + 1 sits L_k along link k's +z: written out (the product of the 4x4
    steps, without batched 4x4 matmuls: 4x faster; the same poses to ~1e-16)."""
    h_c = np.asarray(h_c, dtype=float)
    lead = h_c.shape[:-1]
    rp = rp_direction(finger) * h_c[..., rp_index(finger)] if finger in (1, 2) else np.zeros(lead)
    phi = spec.finger_angles[finger]
    mount = np.array([spec.palm_radius * np.cos(phi), spec.palm_radius * np.sin(phi), 0.0])
    # +x of the finger frame points at the palm axis: the mount angle plus pi.
    a = phi + np.pi + rp
    ca, sa = np.cos(a), np.sin(a)
    theta = np.cumsum(
        np.stack([h_c[..., flexion_index(finger, k)] for k in range(1, N_FLEXION + 1)], axis=-1),
        axis=-1,
    )
    # Angle about y per link (..., 5): 0 for the base, then the summed flexion.
    t = np.concatenate([np.zeros((*lead, 1)), theta], axis=-1)
    c, s = np.cos(t), np.sin(t)
    poses = np.zeros((*lead, 5, 4, 4))
    # Columns of R_base rot_y(t): x = c x_b - s z_b, y = y_b, z = s x_b + c z_b, with
    # x_b = (ca, sa, 0), y_b = (-sa, ca, 0), z_b = (0, 0, 1).
    cab, sab = ca[..., None], sa[..., None]
    poses[..., 0, 0] = c * cab
    poses[..., 1, 0] = c * sab
    poses[..., 2, 0] = -s
    poses[..., 0, 1] = -sab
    poses[..., 1, 1] = cab
    poses[..., 0, 2] = s * cab
    poses[..., 1, 2] = s * sab
    poses[..., 2, 2] = c
    poses[..., 3, 3] = 1.0
    # Joint k + 1 = joint k + L_k z_k (z_k: link k's +z axis).
    lengths = np.asarray(spec.link_lengths[:N_FLEXION], dtype=float)
    steps = poses[..., :N_FLEXION, :3, 2] * lengths[:, None]  # (..., 4, 3)
    poses[..., 0, :3, 3] = mount
    poses[..., 1:, :3, 3] = mount + np.cumsum(steps, axis=-2)
    return poses


def fingertip_position(
    finger: int, h_c: np.ndarray, spec: GripperSpec = DEFAULT_SPEC
) -> np.ndarray:
    """Tip of the distal link in the palm frame, (..., 3)."""
    last = finger_link_poses(finger, h_c, spec)[..., N_FLEXION, :, :]
    tip: np.ndarray = last[..., :3, 3] + last[..., :3, 2] * spec.link_lengths[N_FLEXION]
    return tip


def closing_direction(
    finger: int, rp_rad: float = 0.0, spec: GripperSpec = DEFAULT_SPEC
) -> np.ndarray:
    """Unit vector in the palm plane along which `finger` pushes what it closes on
    (its frame's +x, towards the palm axis, turned by its RP joint): (2,)."""
    rp = rp_direction(finger) * rp_rad if finger in (1, 2) else 0.0
    a = spec.finger_angles[finger] + np.pi + rp
    return np.array([np.cos(a), np.sin(a)])


def _rp_in_range(rp_rad: tuple[float, float], spec: GripperSpec) -> np.ndarray:
    """The RP angles within the joints' range: a reading a little past a stop is
    at the stop."""
    return np.asarray(np.clip(np.asarray(rp_rad, dtype=float), spec.rp.lower, spec.rp.upper))


def fingers_oppose(
    fingers: Iterable[int], rp_rad: tuple[float, float], spec: GripperSpec = DEFAULT_SPEC
) -> bool:
    """Whether two of `fingers` close against each other at this RP setting: their
    closing directions more than 90 degrees apart. The thumb and either finger
    always do; the two RP fingers only below RP 15/15 (120 degrees apart at 0/0,
    60 at 30/30, side by side at 60/60, where without the thumb nothing holds the
    object against them)."""
    rp = _rp_in_range(rp_rad, spec)
    dirs = [
        closing_direction(f, rp[f - 1] if f in (1, 2) else 0.0, spec) for f in sorted(set(fingers))
    ]
    return any(float(a @ b) < 0.0 for i, a in enumerate(dirs) for b in dirs[i + 1 :])


def thumb_balance(rp_rad: tuple[float, float], spec: GripperSpec = DEFAULT_SPEC) -> float:
    """The thumb's tendon tension per finger tension at which the three contact
    forces cancel along the thumb's closing line (the links are alike, so a
    tendon's pull maps to the same contact force on each): the fingers' closing
    directions projected on the opposite of the thumb's. 1 at RP 0/0 (the Y
    tripod: each finger at 120 degrees to the thumb), 1.73 at 30/30, 2 at 60/60
    (both fingers face it). The angles count within the RP joints' range (a
    reading a little past a stop is at the stop), where it is at least 1."""
    thumb = closing_direction(0, 0.0, spec)
    rp = _rp_in_range(rp_rad, spec)
    return -sum(float(closing_direction(f, rp[f - 1], spec) @ thumb) for f in (1, 2))
