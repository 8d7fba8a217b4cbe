"""Gripper physics in pybullet: tendons and springs close the fingers, the
four-bar makes pinch and enveloping grasps, contacts stop the fingers while the
servo stalls at its current cap, and the RP joints turn when pushed, latch
under tension and release without it."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from rpgrip.host.spec import DEFAULT_SPEC, SERVO_MODELS, finger_link_name, flexion_index
from rpgrip.host.urdf import link_inertials, write_gripper_urdf
from rpgrip.sim.gripper_physics import (
    GripperPhysics,
    four_bar_torque,
    joint2_moment_arm,
    joint2_tendon_length,
)

DT = 1e-3
SPEC = DEFAULT_SPEC
DEG = math.pi / 180
THUMB_KT = SERVO_MODELS["XM540-W270"].torque_constant
R_DRIVE = SPEC.drive_pulley_radius


@pytest.fixture(scope="module")
def urdf(tmp_path_factory):
    return str(write_gripper_urdf(tmp_path_factory.mktemp("models") / "gripper.urdf"))


class Scene:
    """A DIRECT client with the gripper (palm up at the origin unless told)."""

    def __init__(self, urdf: str, fixed: bool = True, height: float = 0.0) -> None:
        self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setTimeStep(DT, physicsClientId=self.client)
        self.body = p.loadURDF(
            urdf, [0, 0, height], useFixedBase=fixed, physicsClientId=self.client
        )
        self.physics = GripperPhysics(self.client, self.body)
        self.link = self.physics.link_ids

    def run(self, seconds: float, every: int = 10, push=None) -> list:
        """Step; returns every `every`-th snapshot. `push(i)` runs before each step."""
        out = []
        for i in range(round(seconds / DT)):
            if push is not None:
                push(i)
            p.stepSimulation(physicsClientId=self.client)
            self.physics.step(DT)
            if i % every == 0:
                out.append(self.physics.snapshot)
        out.append(self.physics.snapshot)
        return out

    def static_body(self, shape: int, position, orientation=(0, 0, 0, 1)) -> int:
        return p.createMultiBody(
            0,
            shape,
            basePosition=position,
            baseOrientation=orientation,
            physicsClientId=self.client,
        )

    def box(self, half_extents, position) -> int:
        shape = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=half_extents, physicsClientId=self.client
        )
        return self.static_body(shape, position)

    def touching(self, other: int) -> set[str]:
        names = {v: k for k, v in self.link.items()}
        points = p.getContactPoints(self.body, other, physicsClientId=self.client)
        return {names.get(c[3], "palm") for c in points}

    def torque_on(self, link_name: str, torque) -> None:
        p.applyExternalTorque(
            self.body,
            self.link[link_name],
            list(torque),
            p.WORLD_FRAME,
            physicsClientId=self.client,
        )

    def close(self) -> None:
        p.disconnect(self.client)


def thumb(snap) -> np.ndarray:
    i = flexion_index(0, 1)
    return snap.h_c[i : i + 4]


# --- the pinch: a flat box in front of the thumb's pads ------------------------------
@pytest.fixture(scope="module")
def pinch(urdf):
    scene = Scene(urdf)
    # Face 10 mm in front of the thumb's pads (x = 0.030 at the open pose), clear of
    # fingers 1 and 2, taller than the finger (a shorter one gets the tip curled over it).
    box = scene.box([0.015, 0.015, 0.07], [0.005, 0.0, 0.09])
    scene.physics.command_winding(0, 9.0, 0.6)
    snaps = scene.run(1.5)
    touching = scene.touching(box)
    scene.close()
    return snaps, touching


def test_pinch_on_a_flat_box_keeps_distal_links_parallel(pinch):
    snaps, touching = pinch
    assert len(touching & {"f0_l2", "f0_l3", "f0_l4"}) >= 2, touching
    q = thumb(snaps[-1])
    assert q[0] > 8 * DEG  # the proximal link turned to bring the pads to the box
    assert abs(q[0] + q[1]) < 2 * DEG  # link 2 parallel to the finger base (four-bar)
    assert abs(q[2]) < 3 * DEG and abs(q[3]) < 3 * DEG  # links 3, 4 in line with it
    assert abs(q.sum()) < 3 * DEG  # the fingertip still along the palm normal
    # ... and it came in parallel: link 2 never tilted on the way.
    assert max(abs(thumb(s)[0] + thumb(s)[1]) for s in snaps) < 2 * DEG


def test_finger_stops_on_contact_and_the_motor_stalls_at_its_current_cap(pinch):
    snaps, _ = pinch
    last = snaps[-1]
    motor = last.motors[0]
    assert motor.current == pytest.approx(0.6, rel=0.01)  # pulling at the cap
    assert abs(motor.velocity) < 0.05  # stalled (what TendonDrive.wait_settled looks for)
    assert last.winding[0] < 9.0 - 3.0  # far short of its goal
    assert last.tension[0] == pytest.approx(THUMB_KT * 0.6 / R_DRIVE, rel=0.05)
    recent = [thumb(s) for s in snaps[-21:]]  # the last 0.2 s
    assert np.ptp(recent, axis=0).max() < 0.2 * DEG  # the finger stands still


# --- the envelope: a cylinder across the thumb's proximal link --------------------------
@pytest.fixture(scope="module")
def envelope(urdf):
    scene = Scene(urdf)
    radius = 0.022
    shape = p.createCollisionShape(
        p.GEOM_CYLINDER, radius=radius, height=0.03, physicsClientId=scene.client
    )
    axis_y = p.getQuaternionFromEuler([math.pi / 2, 0, 0])
    cylinder = scene.static_body(shape, [0.030 - radius - 0.007, 0.0, 0.055], axis_y)
    scene.physics.command_winding(0, 9.0, 0.6)
    snaps = scene.run(1.5)
    touching = scene.touching(cylinder)
    scene.close()
    return snaps, touching


def test_closing_on_a_cylinder_wraps_it(envelope, pinch):
    snaps, touching = envelope
    assert len(touching & {"f0_l1", "f0_l2", "f0_l3", "f0_l4"}) >= 3, touching
    q = thumb(snaps[-1])
    assert q[1] > 25 * DEG  # joint 2 went forward past the cam
    assert q[2] > 15 * DEG and q[3] > 15 * DEG  # the distal links curl round
    assert q[0] + q[1] > 20 * DEG  # link 2 no longer parallel: the enveloping grasp
    assert thumb(pinch[0][-1])[0:2].sum() < 2 * DEG  # unlike the pinch
    assert abs(snaps[-1].motors[0].velocity) < 0.1


# --- free closing --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def free_close(urdf):
    scene = Scene(urdf)
    for finger, amps in ((0, 1.0), (1, 0.5), (2, 0.5)):
        scene.physics.command_winding(finger, 9.0, amps)
    snaps = scene.run(2.0)
    scene.close()
    return snaps


def test_free_closing_starts_parallel_then_curls_to_the_stops(free_close):
    early = [s for s in free_close if 3 * DEG < thumb(s)[0] < 25 * DEG]
    assert len(early) >= 3
    for s in early:
        q = thumb(s)
        assert abs(q[0] + q[1]) < 2 * DEG  # parallel phase: link 2 keeps its orientation
        assert q[2] < 3 * DEG and q[3] < 3 * DEG
    last = free_close[-1]
    for finger, amps in ((0, 1.0), (1, 0.5), (2, 0.5)):
        i = flexion_index(finger, 1)
        assert last.h_c[i : i + 4] == pytest.approx(SPEC.flexion_upper, abs=3 * DEG)
        assert last.motors[finger].current == pytest.approx(amps, rel=0.01)


def test_unsensed_joints_are_not_linear_in_motor_and_sensed_joints(free_close):
    """The host models joints 3, 4 as linear in (motor, h_1, h_2, 1) (paper eq. 1).
    The physics is not: the best linear fit over a closing still misses by degrees."""
    rows = np.array([[s.winding[0], *thumb(s)[:2], 1.0] for s in free_close])
    for joint in (2, 3):
        target = np.array([thumb(s)[joint] for s in free_close])
        w, *_ = np.linalg.lstsq(rows, target, rcond=None)
        assert np.abs(rows @ w - target).max() > 5 * DEG


def test_cam_and_four_bar_profiles():
    r_min, r_max = SPEC.four_bar.moment_arm_min, SPEC.joint_pulley_radii[1]
    assert joint2_moment_arm(-20 * DEG) == pytest.approx(r_min)
    assert joint2_moment_arm(SPEC.four_bar.cam_full + 0.1) == pytest.approx(r_max)
    # The tendon length is the integral of the arm.
    q = np.linspace(-30 * DEG, 100 * DEG, 2001)
    arms = np.array([joint2_moment_arm(x) for x in q])
    integral = np.concatenate([[0], np.cumsum((arms[1:] + arms[:-1]) / 2 * np.diff(q))])
    lengths = np.array([joint2_tendon_length(x) for x in q])
    assert np.allclose(
        lengths - lengths[np.argmin(abs(q))], integral - integral[np.argmin(abs(q))], atol=1e-7
    )
    assert joint2_tendon_length(0.0) == 0.0
    # The four-bar holds psi = 0 with its preload both ways, stiffer backward.
    pre = SPEC.spring_preload[1]
    assert four_bar_torque(0.2) == pytest.approx(pre + SPEC.spring_stiffness[1] * 0.2, rel=1e-3)
    assert four_bar_torque(-0.2) < -pre - 0.1


def test_joint_2_is_compliant_both_ways(urdf):
    """Pushing link 2's pad (outward) or its back (inward) at mid-link, tendon slack."""
    scene = Scene(urdf)
    link2 = scene.link["f0_l2"]

    def pad_force(newtons: float, side: int):
        def push(i: int) -> None:
            state = p.getLinkState(
                scene.body, link2, computeForwardKinematics=True, physicsClientId=scene.client
            )
            rot = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            at = np.array(state[4]) + rot @ np.array([side * 0.008, 0.0, 0.0125])
            force = -side * newtons * min(1.0, i / 100) * rot[:, 0]  # ramped over 0.1 s
            p.applyExternalForce(
                scene.body,
                link2,
                force.tolist(),
                at.tolist(),
                p.WORLD_FRAME,
                physicsClientId=scene.client,
            )

        return push

    def psi() -> float:
        q = thumb(scene.physics.snapshot)
        return float(q[0] + q[1])

    try:
        # Inward on its back, past D's initial tension: link 2 tips forward ...
        scene.run(0.3, push=pad_force(4.0, -1))
        assert psi() > 10 * DEG
        scene.run(0.5)  # ... and D brings it back once released.
        assert abs(psi()) < 2 * DEG
        # Outward on the pad (what an object does): the parallel constraint holds ...
        scene.run(0.3, push=pad_force(20.0, 1))
        assert psi() > -2 * DEG
        # ... up to backstop_torque, past which it gives way (a collision).
        limit = SPEC.four_bar.backstop_torque / 0.0125
        scene.run(0.3, push=pad_force(1.5 * limit, 1))
        assert psi() < -5 * DEG
    finally:
        scene.close()


# --- RP joints --------------------------------------------------------------------------
def finger_axes(finger: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mount point, finger +x (towards the palm axis) and +y in the palm plane."""
    phi = SPEC.finger_angles[finger]
    mount = SPEC.palm_radius * np.array([math.cos(phi), math.sin(phi)])
    fx = -np.array([math.cos(phi), math.sin(phi)])
    fy = np.array([math.sin(phi), -math.cos(phi)])
    return mount, fx, fy


def test_unlocked_rp_joint_turns_when_the_finger_is_pushed(urdf):
    """The palm, held by a constraint, moves sideways so finger 1's flexed distal
    links run into a fixed post: the RP joint gives way (and stays unlocked)."""
    z0 = 0.3
    scene = Scene(urdf, fixed=False, height=z0)
    c = scene.client
    try:
        com = p.getDynamicsInfo(scene.body, -1, physicsClientId=c)[3]
        hold = p.createConstraint(
            scene.body,
            -1,
            -1,
            -1,
            p.JOINT_FIXED,
            [0, 0, 0],
            [-v for v in com],
            [0, 0, z0],
            physicsClientId=c,
        )
        p.changeConstraint(hold, maxForce=2000, physicsClientId=c)
        # Flex finger 1 a little, then cap the pull below the latch (4 N < lock_tension).
        scene.physics.command_winding(1, 0.25, 0.3)
        scene.run(0.5)
        weak = 4.0 * R_DRIVE / SERVO_MODELS["XM430-W350"].torque_constant
        scene.physics.command_winding(1, 0.25, weak)
        assert thumb(scene.physics.snapshot)[0] == pytest.approx(0.0, abs=1 * DEG)
        assert scene.physics.snapshot.h_c[flexion_index(1, 1)] > 10 * DEG
        mount, fx, fy = finger_axes(1)
        # A smooth round post beside the distal links (which the flexion moved 15 mm
        # towards the palm axis: the lever), on the finger's -y side.
        post = mount + 0.016 * fx - 0.025 * fy
        shape = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=0.003, height=0.04, physicsClientId=c
        )
        post_id = scene.static_body(shape, [post[0], post[1], z0 + 0.095])
        p.changeDynamics(post_id, -1, lateralFriction=0.2, physicsClientId=c)

        def move(i: int) -> None:
            target = np.array([0.0, 0.0, z0])
            target[:2] -= fy * 0.017 * min(1.0, i / 1000)
            p.changeConstraint(
                hold, jointChildPivot=target.tolist(), maxForce=2000, physicsClientId=c
            )

        snaps = scene.run(1.2, push=move)
        assert scene.touching(post_id)
        assert snaps[-1].h_c[0] > 10 * DEG  # rp1 turned (counter-clockwise)
        assert abs(snaps[-1].h_c[1]) < 0.5 * DEG  # rp2 did not
        assert not any(s.rp_locked[0] for s in snaps)
    finally:
        scene.close()


def test_rp_joint_holds_still_under_gravity_when_unlocked(urdf):
    scene = Scene(urdf)
    try:
        # Palm normal horizontal: gravity now turns the flexed finger about the RP axis.
        p.resetBasePositionAndOrientation(
            scene.body, [0, 0, 0.3], p.getQuaternionFromEuler([math.pi / 2, 0, 0])
        )
        h = np.zeros(14)
        h[0] = 40 * DEG
        scene.physics.reset(h)
        scene.physics.command_winding(1, 0.3, 0.0225)
        snaps = scene.run(1.0)
        assert snaps[-1].h_c[flexion_index(1, 1)] > 10 * DEG
        assert snaps[-1].h_c[0] == pytest.approx(40 * DEG, abs=0.5 * DEG)
    finally:
        scene.close()


def test_rp_latch_locks_at_a_tooth_holds_and_releases(urdf):
    scene = Scene(urdf)
    physics = scene.physics
    friction = SPEC.rp.friction_torque
    up = np.array([0.0, 0.0, 1.0])

    def rp1() -> float:
        return float(physics.snapshot.h_c[0])

    def twist(torque: float, seconds: float) -> float:
        start = rp1()
        scene.run(seconds, push=lambda i: scene.torque_on(finger_link_name(1, 0), torque * up))
        return rp1() - start

    try:
        h = np.zeros(14)
        h[0] = 22 * DEG
        physics.reset(h)
        # Unlocked: friction holds below its torque, gives way above.
        assert abs(twist(0.5 * friction, 0.2)) < 0.3 * DEG
        assert twist(12.5 * friction, 0.1) > 5 * DEG
        physics.reset(h)
        # Wind part way (the springs need ~9 N there): the latch engages at the
        # nearest tooth.
        physics.command_winding(1, 0.7, 0.6)
        scene.run(0.8)
        snap = physics.snapshot
        assert snap.rp_locked[0] and snap.tension[1] > SPEC.rp.lock_tension
        assert snap.rp_tooth[0] == pytest.approx(20 * DEG)
        assert rp1() == pytest.approx(20 * DEG, abs=0.3 * DEG)
        for torque in (12.5 * friction, -12.5 * friction):
            assert abs(twist(torque, 0.5)) < 0.3 * DEG
        # Hysteresis: back to a closing whose springs need a tension between the
        # thresholds: it stays latched ...
        physics.command_winding(1, 0.35, 0.6)
        scene.run(0.8)
        snap = physics.snapshot
        assert SPEC.rp.unlock_tension < snap.tension[1] < SPEC.rp.lock_tension
        assert snap.rp_locked[0]
        assert abs(twist(12.5 * friction, 0.3)) < 0.3 * DEG
        # ... and releasing the tendon unlocks it: it turns again.
        physics.command_winding(1, 0.0, 0.3)
        scene.run(0.5)
        assert physics.snapshot.tension[1] < SPEC.rp.unlock_tension
        assert not physics.snapshot.rp_locked[0]
        assert twist(12.5 * friction, 0.1) > 5 * DEG
    finally:
        scene.close()


def test_time_steps_above_the_stable_limit_are_refused(urdf):
    scene = Scene(urdf)
    try:
        with pytest.raises(ValueError, match="max_dt"):
            scene.physics.step(1.0 / 240.0)
    finally:
        scene.close()


def test_model_inertias_are_used_whatever_the_load_flags(urdf):
    """pybullet computes inertia from collision shapes unless told otherwise; the
    physics puts the model's back (the light links' stability depends on them)."""
    scene = Scene(urdf)
    try:
        for name, inertial in link_inertials(SPEC).items():
            link = scene.link.get(name, -1)
            info = p.getDynamicsInfo(scene.body, link, physicsClientId=scene.client)
            assert info[2] == pytest.approx(inertial.diag, rel=1e-9), name
    finally:
        scene.close()


def test_the_per_step_model_is_the_documented_functions_to_the_bit(urdf, monkeypatch):
    """The hot path binds the spec once and inlines the model; for joints all over
    their ranges (past the stops too, both ways of psi) its tensions and joint
    torques equal those of joint2_moment_arm, tendon_length, four_bar_torque and
    flexion_spring_torque exactly."""
    from rpgrip.sim import gripper_physics as gp

    scene = Scene(urdf)
    ph = scene.physics
    applied: dict[str, list[float]] = {}
    real = p.setJointMotorControlArray

    def spy(body, joints, mode, **kw):
        if mode == p.TORQUE_CONTROL:
            applied["torques"] = list(kw["forces"])
        return real(body, joints, mode, **kw)

    monkeypatch.setattr(gp.p, "setJointMotorControlArray", spy)
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(SPEC.flexion_lower), np.asarray(SPEC.flexion_upper)
    for finger in range(3):
        ph.command_winding(finger, 3.0, 0.8)
    for _ in range(40):
        for m in range(3):
            for k in range(1, 5):
                span = hi[k - 1] - lo[k - 1]
                q = rng.uniform(lo[k - 1] - 0.1 * span, hi[k - 1] + 0.1 * span)
                p.resetJointState(scene.body, ph.joint_ids[flexion_index(m, k)], q,
                                  rng.normal(0, 2.0), physicsClientId=scene.client)  # fmt: skip
        ph.step(DT)
        snap = ph.snapshot
        for m in range(3):
            i0 = flexion_index(m, 1)
            q, qd = snap.h_c[i0 : i0 + 4], snap.h_c_dot[i0 : i0 + 4]
            w, wd = snap.winding[m], ph._direction[m] * snap.motors[m].velocity
            r, R = SPEC.joint_pulley_radii, SPEC.drive_pulley_radius
            r2 = joint2_moment_arm(q[1], SPEC)
            stretch = R * w - gp.tendon_length(gp._on_range(q, SPEC), SPEC)
            rate = R * wd - (r[0] * qd[0] + r2 * qd[1] + r[2] * qd[2] + r[3] * qd[3])
            ks, cs = SPEC.tendon.stiffness, SPEC.tendon.damping
            tension = max(0.0, ks * stretch + cs * rate) if stretch > 0.0 else 0.0
            assert snap.tension[m] == tension
            d = four_bar_torque(q[0] + q[1], qd[0] + qd[1], SPEC)
            c = SPEC.body.joint_damping
            expected = [
                tension * r[0] - gp.flexion_spring_torque(1, q[0], SPEC) - d - c * qd[0],
                tension * r2 - d - c * qd[1],
                tension * r[2] - gp.flexion_spring_torque(3, q[2], SPEC) - c * qd[2],
                tension * r[3] - gp.flexion_spring_torque(4, q[3], SPEC) - c * qd[3],
            ]
            got_m = applied["torques"][4 * m : 4 * m + 4]
            for k, (got, want) in enumerate(zip(got_m, expected, strict=True)):
                if want > gp.STOP_HOLD and q[k] >= hi[k] - gp.STOP_BAND:
                    want = gp.STOP_HOLD  # on the stop, only a holding torque
                elif want < -gp.STOP_HOLD and q[k] <= lo[k] + gp.STOP_BAND:
                    want = -gp.STOP_HOLD
                assert got == want
    p.disconnect(scene.client)
