"""Kinematics of the arm with the gripper: Pinocchio, from the URDF the simulator loads.

    model = ArmModel()                      # build/models/iiwa_rpgrip.urdf, on the cell's base
    poses = model.link_poses(q, h_c)        # every link frame, world frame, 4x4 copies
    J = model.jacobian(GRASP_FRAME, q, h_c) # 6 x 7 (linear; angular), world-aligned
    q = model.ik(target, seed=q0)           # IKFailed with the residual if no solution

Arrays: `q` are the 7 arm joints (`ARM_JOINT_NAMES`), `h_c` the gripper's 14
joints in `URDF_JOINT_NAMES` order (the spec's h_c; default all zero). Poses
are 4x4 homogeneous matrices worldMframe; the world is the cell's (`rpgrip.host.cell`):
the model's universe is moved to the arm base pose, so no caller adds it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.errors import RpgripError
from rpgrip.host.spec import GRASP_FRAME, URDF_JOINT_NAMES

FloatArray = NDArray[np.float64]

ARM_JOINT_NAMES: tuple[str, ...] = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
N_ARM = len(ARM_JOINT_NAMES)


class IKFailed(RpgripError, ValueError):
    """No joint configuration within the limits reaches the pose (to tolerance):
    the pose is out of reach, or every solution is rejected (collision). `residual`
    is the best position error reached (m), `rot_residual` its angle error (rad)."""

    def __init__(self, message: str, residual: float = float("nan"), rot_residual: float = 0.0):
        super().__init__(message)
        self.residual = residual
        self.rot_residual = rot_residual


def _se3(m: ArrayLike) -> pin.SE3:
    a = np.asarray(m, dtype=float)
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise ValueError(f"pose: expected a finite 4x4 matrix, got shape {a.shape}")
    return pin.SE3(a[:3, :3].copy(), a[:3, 3].copy())


class ArmModel:
    """Pinocchio model of the iiwa + gripper, universe = world frame."""

    def __init__(self, urdf: str | Path | None = None, base: ArrayLike | None = None) -> None:
        if urdf is None:
            from rpgrip.host.urdf import write_arm_gripper_urdf

            urdf = write_arm_gripper_urdf()
        if base is None:
            from rpgrip.host.cell import default_cell

            base = default_cell().arm.base_pose.matrix
        self.urdf = Path(urdf)
        self.base = np.asarray(base, dtype=float).copy()
        model = pin.buildModelFromUrdf(str(self.urdf))
        self.geometry = pin.buildGeomFromUrdf(model, str(self.urdf), pin.GeometryType.COLLISION)
        b = _se3(self.base)
        # Move everything hanging off the universe by the base pose.
        for j in range(1, model.njoints):
            if model.parents[j] == 0:
                model.jointPlacements[j] = b * model.jointPlacements[j]
        for f in model.frames:
            if f.parentJoint == 0 and f.name != "universe":
                f.placement = b * f.placement
        for g in self.geometry.geometryObjects:
            if g.parentJoint == 0:
                g.placement = b * g.placement
        self.model = model
        self.data = model.createData()
        self._arm_idx = np.array([model.joints[model.getJointId(n)].idx_q for n in ARM_JOINT_NAMES])
        self._hand_idx = np.array(
            [model.joints[model.getJointId(n)].idx_q for n in URDF_JOINT_NAMES]
        )
        self._arm_v = np.array([model.joints[model.getJointId(n)].idx_v for n in ARM_JOINT_NAMES])
        self.lower = model.lowerPositionLimit[self._arm_idx].copy()
        self.upper = model.upperPositionLimit[self._arm_idx].copy()
        self.hand_lower = model.lowerPositionLimit[self._hand_idx].copy()
        self.hand_upper = model.upperPositionLimit[self._hand_idx].copy()
        self.link_names: tuple[str, ...] = tuple(
            f.name for f in model.frames if f.type == pin.FrameType.BODY
        )

    # --- configurations -------------------------------------------------------
    def configuration(self, q: ArrayLike, h_c: ArrayLike | None = None) -> FloatArray:
        """The full Pinocchio configuration (arm + gripper)."""
        qa = np.asarray(q, dtype=float)
        if qa.shape != (N_ARM,) or not np.isfinite(qa).all():
            raise ValueError(f"arm q: expected 7 finite values, got {qa!r}")
        full = pin.neutral(self.model)
        full[self._arm_idx] = qa
        if h_c is not None:
            h = np.asarray(h_c, dtype=float)
            if h.shape != (len(URDF_JOINT_NAMES),) or not np.isfinite(h).all():
                raise ValueError(f"h_c: expected {len(URDF_JOINT_NAMES)} finite values")
            full[self._hand_idx] = h
        return np.asarray(full, dtype=np.float64)

    def within_limits(self, q: ArrayLike, tol: float = 1e-9) -> bool:
        qa = np.asarray(q, dtype=float)
        return bool(((qa >= self.lower - tol) & (qa <= self.upper + tol)).all())

    def random_q(self, rng: np.random.Generator) -> FloatArray:
        return np.asarray(rng.uniform(self.lower, self.upper), dtype=np.float64)

    # --- kinematics -----------------------------------------------------------
    def frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise KeyError(f"no frame {name!r} in {self.urdf.name}")
        return int(self.model.getFrameId(name))

    def forward(self, q: ArrayLike, h_c: ArrayLike | None = None) -> None:
        """Run FK into `self.data` (all frames); read data.oMf and copy."""
        pin.framesForwardKinematics(self.model, self.data, self.configuration(q, h_c))

    def frame_pose(self, name: str, q: ArrayLike, h_c: ArrayLike | None = None) -> FloatArray:
        """worldMframe as a 4x4 copy."""
        fid = self.frame_id(name)
        self.forward(q, h_c)
        return np.array(self.data.oMf[fid].homogeneous, dtype=np.float64)

    def link_poses(self, q: ArrayLike, h_c: ArrayLike | None = None) -> dict[str, FloatArray]:
        """Every link frame (arm and gripper, tips and grasp frame), 4x4 copies."""
        self.forward(q, h_c)
        return {
            f.name: self.data.oMf[i].homogeneous.copy()
            for i, f in enumerate(self.model.frames)
            if f.type == pin.FrameType.BODY
        }

    def jacobian(
        self,
        name: str,
        q: ArrayLike,
        h_c: ArrayLike | None = None,
        reference: pin.ReferenceFrame = pin.LOCAL_WORLD_ALIGNED,
    ) -> FloatArray:
        """6 x 7 frame Jacobian over the arm joints (rows: linear, angular)."""
        fid = self.frame_id(name)
        full = self.configuration(q, h_c)
        pin.computeJointJacobians(self.model, self.data, full)
        pin.updateFramePlacements(self.model, self.data)
        jac = pin.getFrameJacobian(self.model, self.data, fid, reference)
        return np.array(jac[:, self._arm_v], dtype=np.float64)

    # --- inverse kinematics ---------------------------------------------------
    def _solve_local(
        self,
        fid: int,
        target: pin.SE3,
        q0: FloatArray,
        full: FloatArray,
        iters: int,
        tol_pos: float,
        tol_rot: float,
    ) -> tuple[FloatArray, float, float]:
        """Damped least squares in the frame, clamped to the limits.

        One kinematics pass per iteration: the joint Jacobians' pass places the
        joints, and only this frame is placed from them (the values are those of
        a full frames pass)."""
        q = q0.copy()
        model, data = self.model, self.data
        arm_idx, arm_v, lower, upper = self._arm_idx, self._arm_v, self.lower, self.upper
        damped = 1e-6 * np.eye(6)
        best = (q.copy(), np.inf, np.inf)
        for _ in range(iters):
            full[arm_idx] = q
            pin.computeJointJacobians(model, data, full)
            pose = pin.updateFramePlacement(model, data, fid)
            err = pin.log6(pose.actInv(target)).vector
            ep, er = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if ep + er < best[1] + best[2]:
                best = (q.copy(), ep, er)
            if ep < tol_pos and er < tol_rot:
                return q, ep, er
            jac = pin.getFrameJacobian(model, data, fid, pin.LOCAL)[:, arm_v]
            jlog = pin.Jlog6(pose.actInv(target))
            jj = -jlog @ jac
            dq = -jj.T @ np.linalg.solve(jj @ jj.T + damped, err)
            step = np.abs(dq).max()
            if step > 0.5:
                dq *= 0.5 / step
            q = np.clip(q + dq, lower, upper)
        return best

    def ik(
        self,
        target: ArrayLike,
        frame: str = GRASP_FRAME,
        *,
        seed: ArrayLike | None = None,
        h_c: ArrayLike | None = None,
        restarts: int = 30,
        iters: int = 150,
        tol_pos: float = 1e-4,
        tol_rot: float = 1e-3,
        accept: Callable[[FloatArray], bool] | None = None,
        rng: np.random.Generator | None = None,
    ) -> FloatArray:
        """Arm joints (within the limits) that put `frame` at `target` (4x4, world).

        Tries from `seed` first (the current joints, for a nearby solution), then
        from `restarts` random configurations. `accept(q)` may reject solutions (a
        collision check). Raises `IKFailed` with the best residual if none is found.
        """
        fid = self.frame_id(frame)
        goal = _se3(target)
        rng = rng if rng is not None else np.random.default_rng(0)
        full = self.configuration(np.zeros(N_ARM) if seed is None else seed, h_c)
        starts: list[FloatArray] = []
        if seed is not None:
            starts.append(np.clip(np.asarray(seed, dtype=float), self.lower, self.upper))
        best_pos, best_rot, rejected = np.inf, np.inf, 0
        for k in range(restarts + 1):
            q0 = starts[k] if k < len(starts) else self.random_q(rng)
            q, ep, er = self._solve_local(fid, goal, q0, full, iters, tol_pos, tol_rot)
            if ep < tol_pos and er < tol_rot:
                if accept is None or accept(q):
                    return q
                rejected += 1
            if ep + er < best_pos + best_rot:
                best_pos, best_rot = ep, er
        why = (
            f"{rejected} solutions found but all rejected (collision)"
            if rejected
            else f"best residual {best_pos * 1000:.1f} mm, {np.degrees(best_rot):.2f} deg"
        )
        raise IKFailed(
            f"IK for {frame}: no solution within the joint limits after "
            f"{restarts + 1} starts ({why}); the pose is out of reach or blocked",
            best_pos,
            best_rot,
        )


__all__ = ["ARM_JOINT_NAMES", "N_ARM", "ArmModel", "IKFailed"]
