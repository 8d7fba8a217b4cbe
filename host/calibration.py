"""Calibration of the sensor model (paper eq. 1, 2) by least squares.

Two kinds of reference are accepted:

- joint angles (`fit_from_joint_angles`): a linear least-squares fit per joint;
- tracked poses (`fit_from_tracker_poses`, eq. 2): a tracker on the palm and
  on finger links is seen by a camera; the unknown palm- and link-to-tracker
  transforms are estimated together with the model, by non-linear least
  squares on the relative tracker poses predicted through the finger
  kinematics.

A constant rotation of a link's tracker about its joint axis is
indistinguishable from that joint's offset; a weak prior keeps the tracker
transforms near their nominal mounting, so the offset takes that part. Mount
the trackers as drawn, or the offsets inherit the mounting error.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from rpgrip.host.files import FileFormatError
from rpgrip.host.finger_kinematics import finger_link_poses
from rpgrip.host.sensor_model import COUPLING_TERMS, UNSENSED, SensorModel, coupling_terms
from rpgrip.host.spec import N_JOINTS, N_SENSORS, SENSOR_JOINTS


class CalibrationError(ValueError):
    """The data cannot determine the model (too few, degenerate or non-finite samples)."""


def _check_readings(
    counts: np.ndarray, motor: np.ndarray, current: np.ndarray, min_samples: int = 8
) -> int:
    n = int(counts.shape[0])
    if counts.shape != (n, N_SENSORS) or motor.shape != (n, 3) or current.shape != (n, 3):
        raise CalibrationError(
            f"need counts (N, 8), motor (N, 3) and current (N, 3); got {counts.shape}, "
            f"{motor.shape}, {current.shape}"
        )
    if n < min_samples:
        raise CalibrationError(
            f"{n} samples are too few; record at least {min_samples} (50+ is better)"
        )
    for name, arr in (("counts", counts), ("motor", motor), ("current", current)):
        if not np.all(np.isfinite(arr)):
            raise CalibrationError(f"{name} contains NaN or inf")
    return n


def _lstsq(a: np.ndarray, b: np.ndarray, what: str) -> np.ndarray:
    if np.linalg.matrix_rank(a) < a.shape[1]:
        raise CalibrationError(
            f"{what}: readings do not vary enough to fit the model; move the joint "
            "over its range while recording"
        )
    solution: np.ndarray = np.linalg.lstsq(a, b, rcond=None)[0]
    return solution


def fit_from_joint_angles(
    counts: np.ndarray, motor: np.ndarray, current: np.ndarray, reference: np.ndarray
) -> SensorModel:
    """Eq. 1 from readings and reference joint angles.

    counts (N, 8) filtered sensor readings, motor (N, 3) filtered motor positions
    in rad, current (N, 3) motor currents in A, reference (N, 14) joint angles in rad.
    """
    counts = np.asarray(counts, dtype=float)
    motor = np.asarray(motor, dtype=float)
    current = np.asarray(current, dtype=float)
    reference = np.asarray(reference, dtype=float)
    n = _check_readings(counts, motor, current)
    if reference.shape != (n, N_JOINTS):
        raise CalibrationError(f"need reference (N, 14), got {reference.shape}")
    if not np.all(np.isfinite(reference)):
        raise CalibrationError("reference contains NaN or inf")
    gain = np.empty(N_SENSORS)
    offset = np.empty(N_SENSORS)
    for ch, joint in enumerate(SENSOR_JOINTS):
        a = np.column_stack([counts[:, ch], np.ones(n)])
        gain[ch], offset[ch] = _lstsq(a, reference[:, joint], f"sensor A{ch}")
    sensed = np.zeros((n, N_JOINTS))
    sensed[:, list(SENSOR_JOINTS)] = counts * gain + offset
    coupling = np.empty((len(UNSENSED), len(COUPLING_TERMS)))
    for k, (idx, finger, j1, j2) in enumerate(UNSENSED):
        a = coupling_terms(motor[:, finger], sensed[:, j1], sensed[:, j2], current[:, finger])
        coupling[k] = _lstsq(a, reference[:, idx], f"joint {idx} (finger {finger})")
    return SensorModel(gain=gain, offset=offset, coupling=coupling)


@dataclass(frozen=True)
class TrackerFit:
    """Result of the tracker-pose calibration."""

    model: SensorModel
    palm_M_palm_tracker: np.ndarray  # (4, 4)
    link_M_tracker: dict[tuple[int, int], np.ndarray]  # (finger, link) -> (4, 4)
    rms_position: float  # m, residual over all samples and trackers
    rms_rotation: float  # rad


def _pose_params(p: np.ndarray) -> np.ndarray:
    """6 params (rotation vector, translation) -> (4, 4)."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix()
    out[:3, 3] = p[3:]
    return out


def _inverse(t: np.ndarray) -> np.ndarray:
    rot = np.swapaxes(t[..., :3, :3], -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = rot
    out[..., :3, 3] = -(rot @ t[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def fit_from_tracker_poses(
    counts: np.ndarray,
    motor: np.ndarray,
    current: np.ndarray,
    camera_M_palm_tracker: np.ndarray,
    camera_M_link_tracker: Mapping[tuple[int, int], np.ndarray],
    initial: SensorModel | None = None,
    nominal_palm_M_tracker: np.ndarray | None = None,
    nominal_link_M_tracker: Mapping[tuple[int, int], np.ndarray] | None = None,
    rotation_scale: float = 0.05,
    prior_weight: float = 1e-2,
) -> TrackerFit:
    """Eq. 2: fit the model and tracker transforms to tracked poses.

    counts (N, 8), motor (N, 3) rad, current (N, 3) A; camera_M_palm_tracker
    (N, 4, 4); for each tracked (finger, link) with link in 0..4,
    camera_M_link_tracker (N, 4, 4).
    Rotation residuals are scaled by `rotation_scale` metres per radian.
    """
    counts = np.asarray(counts, dtype=float)
    motor = np.asarray(motor, dtype=float)
    current = np.asarray(current, dtype=float)
    n = _check_readings(counts, motor, current)
    palm_obs = np.asarray(camera_M_palm_tracker, dtype=float)
    keys = sorted(camera_M_link_tracker)
    if not keys:
        raise CalibrationError("no tracked finger links given")
    obs = []
    for key in keys:
        finger, link = key
        if finger not in (0, 1, 2) or link not in range(5):
            raise CalibrationError(f"tracked link {key}: finger must be 0..2 and link 0..4")
        t = np.asarray(camera_M_link_tracker[key], dtype=float)
        if t.shape != (n, 4, 4) or not np.all(np.isfinite(t)):
            raise CalibrationError(f"tracker poses of {key} must be finite, shape ({n}, 4, 4)")
        obs.append(t)
    if palm_obs.shape != (n, 4, 4) or not np.all(np.isfinite(palm_obs)):
        raise CalibrationError(f"palm tracker poses must be finite, shape ({n}, 4, 4)")
    # What the camera says: palm tracker -> link tracker, (K, N, 4, 4).
    measured = np.stack([_inverse(palm_obs) @ t for t in obs])
    meas_rot = Rotation.from_matrix(measured[..., :3, :3].reshape(-1, 3, 3))

    start = initial or SensorModel.nominal()
    nom_palm = np.eye(4) if nominal_palm_M_tracker is None else nominal_palm_M_tracker
    nom_links = {k: np.eye(4) for k in keys}
    if nominal_link_M_tracker:
        nom_links.update({k: np.asarray(v) for k, v in nominal_link_M_tracker.items()})
    n_coupling = len(COUPLING_TERMS) * len(UNSENSED)
    n_model = 2 * N_SENSORS + n_coupling
    x0_model = np.concatenate([start.gain, start.offset, start.coupling.ravel()])
    scale = np.concatenate([np.abs(start.gain) + 1e-6, np.full(N_SENSORS, 0.1),
                            np.full(n_coupling, 0.1)])  # fmt: skip
    x0 = np.concatenate([np.zeros(n_model), np.zeros(6 * (1 + len(keys)))])

    def unpack(x: np.ndarray) -> tuple[SensorModel, np.ndarray, list[np.ndarray]]:
        m = x0_model + x[:n_model] * scale
        model = SensorModel(
            gain=m[:N_SENSORS],
            offset=m[N_SENSORS : 2 * N_SENSORS],
            coupling=m[2 * N_SENSORS :].reshape(len(UNSENSED), len(COUPLING_TERMS)),
            gripper=start.gripper,
        )
        t = x[n_model:].reshape(-1, 6)
        palm = nom_palm @ _pose_params(t[0])
        links = [nom_links[k] @ _pose_params(t[i + 1]) for i, k in enumerate(keys)]
        return model, palm, links

    def residuals(x: np.ndarray) -> np.ndarray:
        model, palm, links = unpack(x)
        h = model.estimate(counts, motor, current)
        fk = {f: finger_link_poses(f, h) for f in {k[0] for k in keys}}
        pred = np.stack(
            [_inverse(palm) @ fk[f][:, link] @ t for (f, link), t in zip(keys, links, strict=True)]
        )
        pos = (pred[..., :3, 3] - measured[..., :3, 3]).ravel()
        rot_err = Rotation.from_matrix(pred[..., :3, :3].reshape(-1, 3, 3)) * meas_rot.inv()
        rot = rotation_scale * rot_err.as_rotvec().ravel()
        prior = prior_weight * x[n_model:] * rotation_scale
        return np.concatenate([pos, rot, prior])

    sol = least_squares(residuals, x0, method="trf", x_scale=1.0, max_nfev=200)
    model, palm, links = unpack(sol.x)
    r = residuals(sol.x)
    k_pos = measured[..., :3, 3].size
    return TrackerFit(
        model=model,
        palm_M_palm_tracker=palm,
        link_M_tracker=dict(zip(keys, links, strict=True)),
        rms_position=float(np.sqrt(np.mean(r[:k_pos] ** 2))),
        rms_rotation=float(np.sqrt(np.mean(r[k_pos : 2 * k_pos] ** 2)) / rotation_scale),
    )


def tracker_arrays(
    data: dict[str, np.ndarray],
) -> tuple[dict[tuple[int, int], np.ndarray], dict[tuple[int, int], np.ndarray]]:
    """(tracked poses, nominal mounts) by (finger, link) from a recording."""
    poses, mounts = {}, {}
    for name, arr in data.items():
        if name.startswith("tracker_f"):
            f, k = (int(v) for v in name.removeprefix("tracker_f").split("_l"))
            poses[(f, k)] = arr
            mounts[(f, k)] = data.get(f"mount_f{f}_l{k}", np.eye(4))
    return poses, mounts


def fit_recording(
    data: dict[str, np.ndarray],
    rows: np.ndarray | None = None,
    method: str = "chain",
    terms: tuple[str, ...] = COUPLING_TERMS,
) -> TrackerFit:
    """Eq. 2 on a tracker recording (optionally only `rows`), from the nominal model
    and the trackers' nominal mounts (`mount_f<m>_l<k>`, `palm_tracker_mount`;
    identity when absent): `rpgrip calibrate` on the cell, and the simulator's
    calibration session.

    "joint": every parameter at once against every tracker's pose in the palm
    tracker's frame (`fit_from_tracker_poses` as it is). Eq. 1 cannot represent
    joints 3, 4 in stalled grips, and in that fit their residuals pull the sensed
    gains and offsets off (measured: j1/j2 6 deg median where the datasheet
    gives 0.5). "chain" (default) follows the chain as eq. 2 is written, tracker
    t against tracker t + 1: first the sensed channels from the palm and the
    trackers on links 0-2 (which joints 3, 4 do not move), then joints 3 and 4
    of every sample from the relative pose of the trackers on links 2-3 and 3-4,
    and eq. 1's couplings by linear least squares on those, on the coupling
    `terms` (the others 0; ("motor_rad", "h1", "h2", "one") is the paper's form)."""
    try:
        counts, motor, palm = data["counts"], data["motor"], data["palm_tracker"]
        current = data["current"]
    except KeyError as exc:
        raise FileFormatError(f"recording is missing {exc}") from None
    poses, mounts = tracker_arrays(data)
    sel = slice(None) if rows is None else rows
    if method not in ("chain", "joint"):
        raise CalibrationError(f"fit method {method!r}: use 'chain' or 'joint'")
    if not set(terms) <= set(COUPLING_TERMS):
        raise CalibrationError(f"coupling terms {terms}: choose from {COUPLING_TERMS}")
    cols = [k for k, name in enumerate(COUPLING_TERMS) if name in terms]
    use = poses if method == "joint" else {k: v for k, v in poses.items() if k[1] <= 2}
    fit = fit_from_tracker_poses(
        counts[sel], motor[sel], current[sel], palm[sel], {k: v[sel] for k, v in use.items()},
        nominal_palm_M_tracker=data.get("palm_tracker_mount"),
        nominal_link_M_tracker={k: mounts[k] for k in use},
    )  # fmt: skip
    if method == "joint":
        return fit
    c, m, i = counts[sel], motor[sel], current[sel]
    h = fit.model.estimate(c, m, i)
    coupling = fit.model.coupling.copy()
    for n, (idx, finger, j1, j2) in enumerate(UNSENSED):
        joint = (idx - 2) % 4 + 1  # 3 or 4
        k0, k1 = (finger, joint - 1), (finger, joint)
        if k0 not in poses or k1 not in poses:
            raise CalibrationError(f"joint {joint} of finger {finger} needs trackers "
                                   f"on links {joint - 1} and {joint}")  # fmt: skip
        a = poses[k0][sel] @ np.linalg.inv(mounts[k0])
        b = poses[k1][sel] @ np.linalg.inv(mounts[k1])
        rel = np.linalg.inv(a) @ b  # link joint-1 -> link joint: rot_y(theta)
        angle = np.arctan2(rel[:, 0, 2], rel[:, 0, 0])
        a_mat = coupling_terms(m[:, finger], h[:, j1], h[:, j2], i[:, finger])[:, cols]
        if np.linalg.matrix_rank(a_mat) < len(cols):
            raise CalibrationError(f"joint {idx}: readings do not vary enough to fit eq. 1")
        coupling[n] = 0.0
        coupling[n, cols] = np.linalg.lstsq(a_mat, angle, rcond=None)[0]
    model = SensorModel(gain=fit.model.gain, offset=fit.model.offset, coupling=coupling,
                        gripper=fit.model.gripper)  # fmt: skip
    return TrackerFit(model, fit.palm_M_palm_tracker, fit.link_M_tracker, fit.rms_position,
                      fit.rms_rotation)  # fmt: skip


def calibrate_file(data_path: str, out_path: str) -> list[str]:
    """`rpgrip calibrate`: fit from a recording (.npz) and save the model.

    Joint-angle references (`reference`) are used when present, otherwise
    tracked poses (`palm_tracker` and `tracker_f<m>_l<k>`). Returns lines of
    figures for a person to read.
    """
    try:
        with np.load(data_path) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{data_path}: not a readable .npz recording ({exc})") from exc
    try:
        counts, motor, current = arrays["counts"], arrays["motor"], arrays["current"]
    except KeyError as exc:
        raise FileFormatError(f"{data_path}: missing array {exc}") from None
    if "reference" in arrays:
        model = fit_from_joint_angles(counts, motor, current, arrays["reference"])
        err = np.abs(model.estimate(counts, motor, current) - arrays["reference"])
        lines = [
            f"joint-angle fit: residual median {np.degrees(np.median(err)):.2f} deg, "
            f"max {np.degrees(err.max()):.2f} deg over {len(counts)} samples"
        ]
    else:
        if "palm_tracker" not in arrays:
            raise FileFormatError(f"{data_path}: needs 'reference' or 'palm_tracker' + trackers")
        trackers, _ = tracker_arrays(arrays)
        fit = fit_recording(arrays)  # the chain fit, as the simulator's session uses
        model = fit.model
        lines = [
            f"tracker chain fit over {len(counts)} samples, {len(trackers)} trackers: residual "
            f"{fit.rms_position * 1e3:.2f} mm, {np.degrees(fit.rms_rotation):.2f} deg rms"
        ]
    model.save(out_path)
    return lines
