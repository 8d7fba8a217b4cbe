"""The gripper's actuation in pybullet: servos, tendons, springs, the four-bar of
joint 2 and the RP latches, stepped with the simulation.

    physics = GripperPhysics(client, body)          # body: the gripper or arm + gripper URDF
    while running:
        with world_lock:
            p.stepSimulation(physicsClientId=client)
            physics.step(dt)                        # right after every stepSimulation

Each `step(dt)` reads the joints (the result of the step just taken), advances
the three servos, computes each tendon's tension, latches or releases the RP
joints, sets the joint torques for the next `stepSimulation`, and publishes a
`GripperSnapshot`. Device emulators (the DYNAMIXEL bus through
`PybulletTendonPlant`, the sensor board through `rpgrip.sim.sensors`) read only
snapshots and post commands, so they never touch pybullet from their threads.

The model, per finger (parameters in `rpgrip.host.spec`):

- Servo: `FirstOrderPlant` (current-based position control with its current
  limit, as the emulator's stand-in), loaded by the tendon: load torque =
  tension x drive pulley radius. Its position is the servo shaft angle in rad,
  open at the drive's `open_position` (raw 2048 = pi), winding positive.
- Tendon: taken up by the joints as l(q) = r1 q1 + L2(q2) + r3 q3 + r4 q4, where
  L2 integrates joint 2's cam moment arm (`joint2_moment_arm`); wound on the
  drive pulley as R w. Tension T = k e + c de/dt for the stretch e = R w - l(q)
  > 0, zero when slack (a tendon does not push).
- Joint torques: tau_j = T dl/dq_j minus the extension springs (initial tension
  plus stiffness) minus viscous damping, plus a little Coulomb friction (a
  pybullet velocity motor: implicit, and it adds to applied torques). A joint on
  its stop gets only a holding torque (the stop takes the rest, internally).
- Joint 2, the four-bar (`spec.FourBarSpec`): the linkage acts on
  psi = q1 + q2 (link 2 against the finger base) on joints 1 and 2 alike.
  Forward, D (preloaded extension spring) resists; backward, the parallel
  constraint holds psi >= 0 as an implicit velocity motor on joint 2 of force
  backstop_torque, engaged while it pushes and released once it would pull.
  With the small cam arm early in the closing, link 2 stays parallel to the
  base (pinch); when a contact stops joint 1, the tension rises past D's
  preload, joint 2 passes the cam and the finger wraps (enveloping). Both ways
  are compliant (D's spring; the constraint slips above its torque).
- Contacts do the rest: the joints are torque driven, so the fingers adapt and
  stop on an object while the servo stalls at its current cap.
- RP joint: unlocked, ball-spring friction (velocity motor, target 0, force =
  friction_torque): it stays put but turns when a finger is pushed. The cam and
  latch feel the tension through a first-order lag (latch_time_constant);
  >= lock_tension latches the joint at the nearest tooth (a position motor of
  force latch_torque), <= unlock_tension releases it (hysteresis).
- Inertias: pybullet computes link inertia from the collision shapes unless
  the URDF is loaded with URDF_USE_INERTIA_FROM_FILE; the constructor sets the
  model's (`rpgrip.host.urdf.link_inertials`) either way.

None of this is linear in the motor position, which is why the host's linear
sensor model of joints 3 and 4 has a real error.

Stability: the tendon, springs and joint damping are explicit (computed once
per step, held through it). With the spec's tendon stiffness and the light
links, use a time step of 1/1000 s or less; `step` refuses a larger one
(`max_dt`). pybullet's numSubSteps does not help: the torques are held
through all substeps.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p

from rpgrip.host.dynamixel.control_table import ticks_to_rad
from rpgrip.host.dynamixel.protocol import OperatingMode
from rpgrip.host.rp_lock import RPLock
from rpgrip.host.spec import (
    DEFAULT_SPEC,
    N_FINGERS,
    N_JOINTS,
    N_RP,
    URDF_JOINT_NAMES,
    GripperSpec,
    cam_arm_integral,
    flexion_index,
    joint2_take_up,
    rp_index,
)
from rpgrip.host.tendon_drive import DriveConfig
from rpgrip.host.urdf import link_inertials
from rpgrip.sim.devices.plant import MOTORS, FirstOrderPlant, PlantCommand, PlantState


# --- joint 2's cam ---------------------------------------------------------------
def _smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3.0 - 2.0 * x)


def joint2_moment_arm(q2: float, spec: GripperSpec = DEFAULT_SPEC) -> float:
    """The tendon's moment arm at joint 2 (m): small until the cam, full past it."""
    fb = spec.four_bar
    r_max = spec.joint_pulley_radii[1]
    x = (q2 - fb.cam_start) / (fb.cam_full - fb.cam_start)
    return fb.moment_arm_min + (r_max - fb.moment_arm_min) * _smoothstep(x)


def joint2_tendon_length(q2: float, spec: GripperSpec = DEFAULT_SPEC) -> float:
    """Tendon taken up by joint 2 from q2 = 0 to q2 (m): the integral of its arm
    (`rpgrip.host.spec.joint2_take_up`, which the sensor model uses too)."""
    return float(joint2_take_up(q2, spec))


def tendon_length(q: Sequence[float], spec: GripperSpec = DEFAULT_SPEC) -> float:
    """Tendon taken up by a finger's four flexion joints (m), 0 at the open pose."""
    r = spec.joint_pulley_radii
    return r[0] * q[0] + joint2_tendon_length(q[1], spec) + r[2] * q[2] + r[3] * q[3]


def _on_range(q: Sequence[float], spec: GripperSpec) -> tuple[float, ...]:
    """Joint angles clipped to their ranges: a joint pushed past its stop (the
    constraint solver's slack) does not wind the tendon any further."""
    lo, hi = spec.flexion_lower, spec.flexion_upper
    return tuple(min(max(x, lo[k]), hi[k]) for k, x in enumerate(q))


def four_bar_torque(psi: float, psi_dot: float = 0.0, spec: GripperSpec = DEFAULT_SPEC) -> float:
    """The four-bar's explicit torque (N m, > 0 extends) on joints 1 and 2 at
    psi = q1 + q2: D's initial tension (smoothed over `PSI_SMOOTH`, so it holds
    psi = 0 both ways) and spring forward; backward the weak return spring and
    damper of the parallel constraint (its rigid part is the joint-2 motor)."""
    fb = spec.four_bar
    pre, k = spec.spring_preload[1], spec.spring_stiffness[1]
    if psi >= 0.0:
        return pre * math.tanh(psi / PSI_SMOOTH) + k * psi
    return (
        pre * math.tanh(psi / PSI_SMOOTH)
        + fb.backstop_stiffness * psi
        + (fb.backstop_damping * psi_dot)
    )


PSI_SMOOTH = 2.0 * math.pi / 180.0  # rad: the preload's step, smoothed (stable, no chatter)


def flexion_spring_torque(joint: int, q: float, spec: GripperSpec = DEFAULT_SPEC) -> float:
    """Extension spring of flexion joint 1, 3 or 4 (N m, > 0 extends): initial
    tension plus stiffness; at q <= 0 the joint rests on its stop."""
    pre, k = spec.spring_preload[joint - 1], spec.spring_stiffness[joint - 1]
    return pre * _smoothstep(q / PSI_SMOOTH) + k * max(q, 0.0)


@dataclass(frozen=True)
class _StepConstants:
    """The spec's numbers the per-step tendon model uses, bound once."""

    r: tuple[float, float, float, float]  # joint pulley radii (joint 2's at full cam)
    R: float  # drive pulley radius
    ks: float
    cs: float
    damping: float
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    cam_start: float
    cam_width: float
    arm_min: float
    g0: float  # joint2_tendon_length's g(0)
    pre1: float
    pre2: float
    pre3: float
    pre4: float
    k1: float
    k2: float
    k3: float
    k4: float
    backstop_k: float
    backstop_c: float
    backstop_torque: float
    joint_friction: float

    @classmethod
    def of(cls, spec: GripperSpec) -> _StepConstants:
        fb = spec.four_bar
        width = fb.cam_full - fb.cam_start
        pre, stiff = spec.spring_preload, spec.spring_stiffness
        return cls(
            r=tuple(spec.joint_pulley_radii),  # type: ignore[arg-type]
            R=spec.drive_pulley_radius,
            ks=spec.tendon.stiffness,
            cs=spec.tendon.damping,
            damping=spec.body.joint_damping,
            lower=tuple(spec.flexion_lower),
            upper=tuple(spec.flexion_upper),
            cam_start=fb.cam_start,
            cam_width=width,
            arm_min=fb.moment_arm_min,
            g0=float(cam_arm_integral(0.0, spec)),
            pre1=pre[0], pre2=pre[1], pre3=pre[2], pre4=pre[3],
            k1=stiff[0], k2=stiff[1], k3=stiff[2], k4=stiff[3],
            backstop_k=fb.backstop_stiffness,
            backstop_c=fb.backstop_damping,
            backstop_torque=fb.backstop_torque,
            joint_friction=spec.body.joint_friction,
        )  # fmt: skip


# --- snapshots ---------------------------------------------------------------------
@dataclass(frozen=True)
class GripperSnapshot:
    """Everything the devices read, taken at the end of a physics step."""

    t: float  # simulated seconds since the physics started
    h_c: np.ndarray  # (14,) true joint angles, rad, order of rpgrip.host.spec
    h_c_dot: np.ndarray  # (14,) rad/s
    motors: tuple[PlantState, ...]  # per finger: servo shaft position (rad), velocity, current
    winding: tuple[float, ...]  # per finger: servo angle from open, winding direction (rad)
    tension: tuple[float, ...]  # per finger: tendon tension (N)
    rp_locked: tuple[bool, ...]  # fingers 1, 2
    rp_tooth: tuple[float | None, ...]  # fingers 1, 2: latched tooth angle (rad)


class GripperPhysics:
    """Servos, tendons, springs and RP latches of one gripper body in pybullet."""

    def __init__(
        self,
        client_id: int,
        body_id: int,
        spec: GripperSpec = DEFAULT_SPEC,
        drive: DriveConfig | None = None,
        *,
        max_dt: float = 1.0 / 1000.0,
    ) -> None:
        self.client = client_id
        self.body = body_id
        self.spec = spec
        self.drive = drive or DriveConfig.default(spec)
        self.max_dt = max_dt
        self._k = _StepConstants.of(spec)
        self._t = 0.0
        self._cmd_lock = threading.Lock()
        by_name = {}
        for j in range(p.getNumJoints(body_id, physicsClientId=client_id)):
            info = p.getJointInfo(body_id, j, physicsClientId=client_id)
            by_name[info[1].decode()] = j
        missing = [n for n in URDF_JOINT_NAMES if n not in by_name]
        if missing:
            raise ValueError(f"body {body_id} is not an rpgrip gripper: no joints {missing}")
        # pybullet joint index of each h_c entry, and per finger of its flexion joints.
        self.joint_ids: tuple[int, ...] = tuple(by_name[n] for n in URDF_JOINT_NAMES)
        self._flex_ids = [
            self.joint_ids[flexion_index(m, k)] for m in range(N_FINGERS) for k in range(1, 5)
        ]
        self._j2_ids = [self.joint_ids[flexion_index(m, 2)] for m in range(N_FINGERS)]
        self.link_ids: dict[str, int] = {
            p.getJointInfo(body_id, j, physicsClientId=client_id)[12].decode(): j
            for j in by_name.values()
        }
        self._plants: list[FirstOrderPlant] = []
        self._commands: list[PlantCommand] = []
        self._open_rad: list[float] = []
        self._direction: list[int] = []
        for m in range(N_FINGERS):
            tendon = self.drive.tendon(m)
            open_rad = ticks_to_rad(tendon.open_position)
            self._open_rad.append(open_rad)
            self._direction.append(tendon.direction)
            self._plants.append(FirstOrderPlant(MOTORS[tendon.model], position=open_rad))
            self._commands.append(
                PlantCommand(
                    torque_enabled=False,
                    mode=OperatingMode.CURRENT_BASED_POSITION,
                    goal_position=open_rad,
                    goal_velocity=0.0,
                    goal_current=0.0,
                    current_limit=tendon.current_limit_a,
                )
            )
        self._locks = {f: RPLock(spec.rp) for f in (1, 2)}
        self._tension = [0.0] * N_FINGERS
        self._backstop = [False] * N_FINGERS
        self._latch_tension = [0.0] * N_FINGERS  # what the cams feel (lagged tension)
        self._configure_bodies()
        self.snapshot = self._take_state_and_apply(advance=None)

    # --- set-up ------------------------------------------------------------------
    def _configure_bodies(self) -> None:
        c, b = self.client, self.body
        body = self.spec.body
        inertials = link_inertials(self.spec)
        # The gripper's links only (the arm's, in the arm URDF, are left alone);
        # the palm is the base (-1) of the gripper URDF.
        links = {name: self.link_ids.get(name, -1) for name in inertials}
        for name, link in links.items():
            # pybullet takes inertia from the collision shapes unless the URDF was
            # loaded with URDF_USE_INERTIA_FROM_FILE: use the model's either way.
            p.changeDynamics(
                b,
                link,
                lateralFriction=body.friction,
                localInertiaDiagonal=inertials[name].diag,
                physicsClientId=c,
            )
        # Torque-driven flexion joints: the default motors off, then a little
        # Coulomb friction as a velocity motor (it adds to the applied torques).
        p.setJointMotorControlArray(
            b,
            self._flex_ids,
            p.VELOCITY_CONTROL,
            targetVelocities=[0.0] * len(self._flex_ids),
            forces=[body.joint_friction] * len(self._flex_ids),
            physicsClientId=c,
        )
        for finger in (1, 2):
            self._set_rp_motor(finger)

    def _set_rp_motor(self, finger: int) -> None:
        joint = self.joint_ids[rp_index(finger)]
        lock = self._locks[finger]
        rp = self.spec.rp
        if lock.locked and lock.locked_at is not None:
            p.setJointMotorControl2(
                self.body,
                joint,
                p.POSITION_CONTROL,
                targetPosition=lock.locked_at,
                targetVelocity=0.0,
                force=rp.latch_torque,
                positionGain=LATCH_POSITION_GAIN,
                velocityGain=1.0,
                physicsClientId=self.client,
            )
        else:
            p.setJointMotorControl2(
                self.body,
                joint,
                p.VELOCITY_CONTROL,
                targetVelocity=0.0,
                force=rp.friction_torque,
                physicsClientId=self.client,
            )

    # --- commands (any thread) -----------------------------------------------------
    def set_command(self, finger: int, command: PlantCommand) -> None:
        """The servo command of `finger`'s tendon, held until the next one."""
        with self._cmd_lock:
            self._commands[finger] = command

    def command_winding(self, finger: int, winding_rad: float, current_a: float) -> None:
        """Current-based position goal in tendon terms: wind `winding_rad` from open,
        pulling at most `current_a` (torque on). For tests and scripts."""
        t = self.drive.tendon(finger)
        goal = self._open_rad[finger] + self._direction[finger] * winding_rad
        self.set_command(
            finger,
            PlantCommand(
                torque_enabled=True,
                mode=OperatingMode.CURRENT_BASED_POSITION,
                goal_position=goal,
                goal_velocity=0.0,
                goal_current=self._direction[finger] * min(abs(current_a), t.current_limit_a),
                current_limit=t.current_limit_a,
            ),
        )

    def command(self, finger: int) -> PlantCommand:
        with self._cmd_lock:
            return self._commands[finger]

    # --- stepping (the owner's thread, pybullet lock held) ---------------------------
    def step(self, dt: float) -> None:
        """Advance by `dt` (the step pybullet just took); publishes a new `snapshot`."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if dt > self.max_dt * (1 + 1e-9):
            raise ValueError(
                f"dt {dt:.5f} s is above max_dt {self.max_dt:.5f} s: the tendon model is "
                "stable only for small steps (use setPhysicsEngineParameter(fixedTimeStep=...) "
                "or numSubSteps, or pass a larger max_dt at your own risk)"
            )
        self.snapshot = self._take_state_and_apply(advance=dt)

    def advance(self, steps: int, dt: float) -> GripperSnapshot:
        """`steps` times stepSimulation + step (tests and simple owners)."""
        for _ in range(steps):
            p.stepSimulation(physicsClientId=self.client)
            self.step(dt)
        return self.snapshot

    def _take_state_and_apply(self, advance: float | None) -> GripperSnapshot:
        # The hot path, once per physics step: the model of the functions above
        # (joint2_moment_arm, tendon_length, four_bar_torque, flexion_spring_torque)
        # with the spec's numbers bound once (`_StepConstants`); the same arithmetic
        # in the same order, so the results are the functions' to the bit
        # (tests/test_gripper_physics.py checks it).
        k = self._k
        states = p.getJointStates(self.body, self.joint_ids, physicsClientId=self.client)
        q = [s[0] for s in states]
        qd = [s[1] for s in states]
        if advance is not None:
            self._t += advance
        with self._cmd_lock:
            commands = list(self._commands)
        r0, r1_max, r2, r3 = k.r
        R, ks, cs, damping = k.R, k.ks, k.cs, k.damping
        lo1, lo2, lo3, lo4 = k.lower
        hi1, hi2, hi3, hi4 = k.upper
        motors: list[PlantState] = []
        winding: list[float] = []
        torques: list[float] = []
        j2_targets: list[float] = []
        j2_forces: list[float] = []
        tension_now = self._tension
        for m in range(N_FINGERS):
            plant = self._plants[m]
            sign = self._direction[m]
            plant.load_torque = sign * tension_now[m] * R
            if advance is None:
                state = PlantState(plant.position, plant.velocity, plant.current)
            else:
                state = plant.step(commands[m], self._t)
            motors.append(state)
            w = sign * (state.position - self._open_rad[m])
            wd = sign * state.velocity
            winding.append(w)
            i0 = N_RP + 4 * m
            q1, q2, q3, q4 = q[i0 : i0 + 4]
            d1, d2, d3, d4 = qd[i0 : i0 + 4]
            # joint2_moment_arm(q2)
            x = (q2 - k.cam_start) / k.cam_width
            x = min(1.0, max(0.0, x))
            r2q = k.arm_min + (r1_max - k.arm_min) * (x * x * (3.0 - 2.0 * x))
            # tendon_length(_on_range(q)), joint 2's part by joint2_tendon_length
            c1 = min(max(q1, lo1), hi1)
            c2 = min(max(q2, lo2), hi2)
            c3 = min(max(q3, lo3), hi3)
            c4 = min(max(q4, lo4), hi4)
            u = (c2 - k.cam_start) / k.cam_width
            if u <= 0.0:
                integral = 0.0
            elif u >= 1.0:
                integral = 0.5 + (u - 1.0)
            else:
                integral = u * u * u - 0.5 * u * u * u * u
            l2 = k.arm_min * c2 + (r1_max - k.arm_min) * (k.cam_width * integral - k.g0)
            stretch = R * w - (r0 * c1 + l2 + r2 * c3 + r3 * c4)
            rate = R * wd - (r0 * d1 + r2q * d2 + r2 * d3 + r3 * d4)
            tension = max(0.0, ks * stretch + cs * rate) if stretch > 0.0 else 0.0
            tension_now[m] = tension
            psi, psi_dot = q1 + q2, d1 + d2
            # four_bar_torque(psi, psi_dot)
            if psi >= 0.0:
                d = k.pre2 * math.tanh(psi / PSI_SMOOTH) + k.k2 * psi
            else:
                d = (
                    k.pre2 * math.tanh(psi / PSI_SMOOTH)
                    + k.backstop_k * psi
                    + (k.backstop_c * psi_dot)
                )
            # The parallel constraint (psi >= 0), implicit: a velocity motor on joint
            # 2 that cancels the backward motion and takes back a violation, with at
            # most backstop_torque. Engaged when psi would cross 0 this step; released
            # once it pulls instead of pushes (something drives psi forward).
            engaged = self._backstop[m]
            if engaged:
                engaged = psi < BACKSTOP_RELEASE and states[i0 + 1][3] >= 0.0
            else:
                engaged = psi + psi_dot * (advance or 0.0) < 0.0 or psi < 0.0
            self._backstop[m] = engaged
            if engaged:
                j2_targets.append(-d1 + BACKSTOP_RECOVERY * max(0.0, -psi))
                j2_forces.append(k.backstop_torque)
            else:
                j2_targets.append(0.0)
                j2_forces.append(k.joint_friction)
            # flexion_spring_torque(j, q) of joints 1, 3 and 4
            s1 = min(1.0, max(0.0, q1 / PSI_SMOOTH))
            s3 = min(1.0, max(0.0, q3 / PSI_SMOOTH))
            s4 = min(1.0, max(0.0, q4 / PSI_SMOOTH))
            spring1 = k.pre1 * (s1 * s1 * (3.0 - 2.0 * s1)) + k.k1 * max(q1, 0.0)
            spring3 = k.pre3 * (s3 * s3 * (3.0 - 2.0 * s3)) + k.k3 * max(q3, 0.0)
            spring4 = k.pre4 * (s4 * s4 * (3.0 - 2.0 * s4)) + k.k4 * max(q4, 0.0)
            torques += [
                tension * r0 - spring1 - d - damping * d1,
                tension * r2q - d - damping * d2,
                tension * r2 - spring3 - damping * d3,
                tension * r3 - spring4 - damping * d4,
            ]
        # A joint on its stop: the stop takes the torque (internal to the finger);
        # handing all of it to pybullet's limit constraint on these light links
        # makes the constraint overshoot, so only a holding torque is applied.
        lower, upper = k.lower, k.upper
        for n, tau in enumerate(torques):
            j = n % 4
            qn = q[N_RP + n]
            if tau > STOP_HOLD and qn >= upper[j] - STOP_BAND:
                torques[n] = STOP_HOLD
            elif tau < -STOP_HOLD and qn <= lower[j] + STOP_BAND:
                torques[n] = -STOP_HOLD
        p.setJointMotorControlArray(
            self.body,
            self._flex_ids,
            p.TORQUE_CONTROL,
            forces=torques,
            physicsClientId=self.client,
        )
        p.setJointMotorControlArray(
            self.body,
            self._j2_ids,
            p.VELOCITY_CONTROL,
            targetVelocities=j2_targets,
            forces=j2_forces,
            physicsClientId=self.client,
        )
        # The cam and latch follow the tension through their own inertia and springs:
        # a first-order lag, so a tension spike of a millisecond does not latch.
        lag = 1.0 if not advance else min(1.0, advance / self.spec.rp.latch_time_constant)
        for finger, lock in self._locks.items():
            felt = self._latch_tension[finger]
            self._latch_tension[finger] = felt + (self._tension[finger] - felt) * lag
            was = lock.locked
            lock.update(self._latch_tension[finger], q[rp_index(finger)])
            if lock.locked != was:
                self._set_rp_motor(finger)
        return GripperSnapshot(
            t=self._t,
            h_c=np.array(q),
            h_c_dot=np.array(qd),
            motors=tuple(motors),
            winding=tuple(winding),
            tension=tuple(self._tension),
            rp_locked=tuple(self._locks[f].locked for f in (1, 2)),
            rp_tooth=tuple(self._locks[f].locked_at for f in (1, 2)),
        )

    # --- reading ---------------------------------------------------------------------
    def true_joint_angles(self) -> np.ndarray:
        """h_c (14,) of the latest snapshot, rad, in rpgrip.host.spec order."""
        return self.snapshot.h_c.copy()

    @property
    def rp_locked(self) -> dict[int, bool]:
        locked = self.snapshot.rp_locked
        return {1: locked[0], 2: locked[1]}

    def reset(self, h_c: Sequence[float] | None = None) -> None:
        """Put the joints at `h_c` (default: open), servos at open with torque off,
        tendons slack, latches released."""
        h = np.zeros(N_JOINTS) if h_c is None else np.asarray(h_c, dtype=float)
        for idx, joint in enumerate(self.joint_ids):
            p.resetJointState(self.body, joint, float(h[idx]), 0.0, physicsClientId=self.client)
        for m in range(N_FINGERS):
            t = self.drive.tendon(m)
            self._plants[m] = FirstOrderPlant(MOTORS[t.model], position=self._open_rad[m])
            self._tension[m] = 0.0
            self._backstop[m] = False
            self._latch_tension[m] = 0.0
            cmd = self.command(m)
            self.set_command(
                m,
                PlantCommand(False, cmd.mode, self._open_rad[m], 0.0, 0.0, cmd.current_limit),
            )
        for f in (1, 2):
            self._locks[f] = RPLock(self.spec.rp)
            self._set_rp_motor(f)
        self.snapshot = self._take_state_and_apply(advance=None)


BACKSTOP_RECOVERY = 20.0  # 1/s: how fast the parallel constraint takes back a violation
BACKSTOP_RELEASE = 0.5 * math.pi / 180.0  # rad: psi above this releases the constraint
STOP_HOLD = 0.05  # N m: what a joint on its stop is still pushed with
STOP_BAND = 0.2 * math.pi / 180.0  # rad: this close to a limit counts as on the stop
LATCH_POSITION_GAIN = 0.5  # pybullet position motor: error fraction corrected per step


class PybulletTendonPlant:
    """`ServoPlant` of one finger's servo on the pybullet physics.

    `step(command, t)` records the command for the physics loop (which applies it
    from its next step on) and returns the servo state of the latest snapshot;
    `t` is the emulator's clock and is not used: time is the physics' own.
    """

    def __init__(self, physics: GripperPhysics, finger: int) -> None:
        if finger not in range(N_FINGERS):
            raise ValueError(f"finger must be 0..{N_FINGERS - 1}, got {finger}")
        self.physics = physics
        self.finger = finger

    def step(self, command: PlantCommand, t: float) -> PlantState:
        self.physics.set_command(self.finger, command)
        return self.physics.snapshot.motors[self.finger]


__all__ = [
    "GripperPhysics",
    "GripperSnapshot",
    "PybulletTendonPlant",
    "four_bar_torque",
    "joint2_moment_arm",
    "joint2_tendon_length",
    "tendon_length",
]
