"""Arm motion: plans in the table + cage scene are exact, collision-free when
re-checked densely, within the velocity/acceleration/jerk limits, and touch
nothing when the simulator (pybullet, ground truth) executes them; impossible
goals raise PlanningFailed instead of returning an approximate path."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pybullet as p
import pytest

from rpgrip.host.arm_driver import SimArmDriver
from rpgrip.host.arm_model import ArmModel
from rpgrip.host.collision import CollisionChecker
from rpgrip.host.motion import (
    DENSE_ANGLE,
    DENSE_STEP,
    Arm,
    MotionLimits,
    MotionPlanner,
    PlanningFailed,
    Sweep,
    dense_check,
    dense_times,
)
from rpgrip.host.spec import GRASP_FRAME, N_JOINTS
from rpgrip.planner.errors import PlannerError
from rpgrip.sim.motion_bench import random_free_configuration
from rpgrip.sim.scenes import get_scene, scene_obstacles
from rpgrip.sim.simulator import HOME_Q, SimOptions, Simulator

OBSTACLES = scene_obstacles(get_scene("table_cage").elements)


def setup_module() -> None:
    from ompl import util as ou

    ou.RNG.setSeed(7)  # the same plans each run (takes effect before OMPL's first RNG)


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel()


@pytest.fixture(scope="module")
def checker(arm: ArmModel) -> CollisionChecker:
    return CollisionChecker(arm, OBSTACLES)


@pytest.fixture(scope="module")
def contact(arm: ArmModel) -> CollisionChecker:
    return CollisionChecker(arm, OBSTACLES, margin=0.0)


@pytest.fixture(scope="module")
def planner(checker: CollisionChecker) -> MotionPlanner:
    return MotionPlanner(checker)


def distance_to_polyline(q: np.ndarray, waypoints: np.ndarray) -> float:
    best = math.inf
    for a, b in itertools.pairwise(waypoints):
        d = b - a
        u = float(np.clip(np.dot(q - a, d) / max(np.dot(d, d), 1e-18), 0.0, 1.0))
        best = min(best, float(np.abs(q - (a + u * d)).max()))
    return best


def test_random_plans_are_collision_free_and_within_limits(
    arm: ArmModel, checker: CollisionChecker, contact: CollisionChecker, planner: MotionPlanner
):
    rng = np.random.default_rng(10)
    lim: MotionLimits = planner.limits
    sweep = Sweep(contact)
    for _ in range(4):
        start = random_free_configuration(arm, checker, rng)
        goal = random_free_configuration(arm, checker, rng)
        plan = planner.plan(start, goal)
        traj = plan.trajectory
        assert np.allclose(traj.positions[0], start) and np.allclose(traj.positions[-1], goal)
        # Dense re-check with no margin: nothing touches; and the samples really are dense.
        n, bad, _ = dense_check(traj, contact, sweep)
        assert bad == 0 and n >= 2
        _, qs = dense_times(traj, sweep)
        corners = sweep.corners(qs)
        assert np.linalg.norm(np.diff(corners, axis=0), axis=2).max() <= DENSE_STEP + 1e-12
        assert np.abs(np.diff(qs, axis=0)).max() <= DENSE_ANGLE + 1e-12
        # Limits, from Ruckig's own profile at 1 ms; jerk from the acceleration.
        t = np.arange(0.0, traj.duration, 1e-3)
        pva = [plan.exact(float(x)) for x in t]
        vel = np.array([v for _, v, _ in pva])
        acc = np.array([a for _, _, a in pva])
        jerk = np.diff(acc, axis=0) / 1e-3
        assert (np.abs(vel) <= lim.velocity * (1 + 1e-6) + 1e-9).all()
        assert (np.abs(acc) <= lim.acceleration * (1 + 1e-6) + 1e-9).all()
        assert (np.abs(jerk) <= lim.jerk * (1 + 1e-6) + 1e-6).all()
        assert (np.abs(traj.velocities) <= lim.velocity * (1 + 1e-6) + 1e-9).all()
        # Phase synchronisation: the trajectory stays on the checked straight segments.
        worst = max(distance_to_polyline(traj.sample(float(x))[0], plan.waypoints) for x in t[::7])
        assert worst < 1e-6


def test_impossible_goals_raise_planning_failed(arm: ArmModel, planner: MotionPlanner):
    # Inside the table: the goal itself collides, and the error names the pair.
    target = arm.frame_pose(GRASP_FRAME, HOME_Q)
    target[2, 3] = -0.03
    inside = arm.ik(target, seed=np.array(HOME_Q))
    with pytest.raises(PlanningFailed, match=r"goal configuration is invalid.*table") as info:
        planner.plan(np.array(HOME_Q), inside)
    assert info.value.reason == "goal"
    with pytest.raises(PlanningFailed, match="joint limits"):
        planner.plan(np.array(HOME_Q), arm.upper + 0.2)


def test_no_exact_path_is_not_returned_as_approximate(arm: ArmModel):
    """Joint 1 may not cross a band around 0: start and goal lie on either side,
    so only an approximate path exists; OMPL reports it, the planner raises."""

    class Band(CollisionChecker):
        def is_valid(self, q) -> bool:  # type: ignore[no-untyped-def]
            return abs(float(q[0])) > 0.2 and super().is_valid(q)

        def collision_free(self, q) -> bool:  # type: ignore[no-untyped-def]
            return abs(float(q[0])) > 0.2 and super().collision_free(q)

    band = Band(arm, OBSTACLES)
    start, goal = np.array(HOME_Q), np.array(HOME_Q)
    start[0], goal[0] = -0.4, 0.4
    with pytest.raises(PlanningFailed, match="no exact path") as info:
        MotionPlanner(band).plan(start, goal, timeout=0.2)
    assert info.value.reason == "no_path"


def test_cartesian_line_and_planner_choice(arm: ArmModel, checker: CollisionChecker):
    mp = MotionPlanner(checker, planner="RRT")
    start = np.array(HOME_Q)
    target = arm.frame_pose(GRASP_FRAME, start)
    target[:3, 3] += [0.05, 0.03, -0.10]
    plan = mp.cartesian(start, target)
    a, b = arm.frame_pose(GRASP_FRAME, start)[:3, 3], target[:3, 3]
    worst = 0.0
    for t in np.linspace(0.0, plan.trajectory.duration, 50):
        x = arm.frame_pose(GRASP_FRAME, plan.trajectory.sample(float(t))[0])[:3, 3]
        u = np.clip(np.dot(x - a, b - a) / np.dot(b - a, b - a), 0, 1)
        worst = max(worst, float(np.linalg.norm(x - (a + u * (b - a)))))
    assert worst < 1e-3
    assert np.allclose(
        arm.frame_pose(GRASP_FRAME, plan.trajectory.positions[-1]), target, atol=1e-3
    )
    assert (np.abs(plan.trajectory.velocities) <= mp.limits.velocity + 1e-9).all()
    down = arm.frame_pose(GRASP_FRAME, start)
    down[2, 3] = -0.05  # through the table
    with pytest.raises(PlanningFailed, match="Cartesian line: collision"):
        mp.cartesian(start, down)
    with pytest.raises(ValueError, match="choose one of"):
        MotionPlanner(checker, planner="NoSuchPlanner")


def test_executed_in_pybullet_without_contact(arm: ArmModel):
    """Plan with the host's model, execute through SimArmDriver, and watch pybullet's
    contact points between the robot and every obstacle at every physics step."""
    with Simulator(SimOptions(scene="table_cage", real_time_factor=0.0, errors=False)) as sim:
        assert sim.world is not None and sim.loop is not None and sim.robot is not None
        client, robot = sim.world.client, sim.robot
        bodies = {sim.world.body(o.name): o.name for o in sim.world.obstacles()}
        touches: list[tuple[str, int, float]] = []
        steps = [0]

        def watch(_t: float) -> None:
            steps[0] += 1
            for body, name in bodies.items():
                for pt in p.getContactPoints(robot, body, physicsClientId=client):
                    if pt[3] >= 0 and pt[8] < 0.0:  # the base (-1) stands on the table
                        touches.append((name, pt[3], pt[8]))

        sim.loop.add_callback(watch)
        driver = SimArmDriver(sim.endpoints.arm_endpoint, timeout=5.0)
        try:
            motion = Arm(driver, model=arm, obstacles=OBSTACLES)
            rng = np.random.default_rng(21)
            goal = random_free_configuration(arm, motion.checker, rng)
            plan = motion.plan_to(goal)
            report = motion.execute(plan)
            assert report.finished and report.max_error < 0.05
            back = motion.move_to(np.array(HOME_Q))
            assert back.finished
            assert np.abs(driver.joint_state().q - np.array(HOME_Q)).max() < 0.02
            # Approach a palm-down grasp over the workspace: plan to 10 cm above it,
            # then a straight line down; the simulator's palm ends where it was asked.
            grasp = np.eye(4)
            grasp[:3, :3] = np.diag([1.0, -1.0, -1.0])  # palm normal (+z) pointing down
            grasp[:3, 3] = [0.02, -0.03, 0.20]  # the open fingers reach ~15 cm below
            reports = motion.approach(grasp, pregrasp_offset=0.10)
            assert all(r.finished for r in reports)
            with sim.locked():
                st = p.getLinkState(robot, sim.physics_link(GRASP_FRAME), physicsClientId=client)
            assert np.linalg.norm(np.array(st[4]) - grasp[:3, 3]) < 0.01
        finally:
            driver.close()
            sim.loop.remove_callback(watch)
        assert steps[0] > 1000
        assert touches == []


def test_sweep_joint_frames_match_pinocchio(arm: ArmModel, checker: CollisionChecker):
    sweep = Sweep(checker)
    rng = np.random.default_rng(30)
    qs = np.array([arm.random_q(rng) for _ in range(20)])
    rot, pos = sweep.joint_frames(qs)
    for i, q in enumerate(qs):
        arm.forward(q)
        for k, jid in enumerate(sweep.joint_ids):
            assert np.allclose(rot[i, k], arm.data.oMi[jid].rotation, atol=1e-12)
            assert np.allclose(pos[i, k], arm.data.oMi[jid].translation, atol=1e-12)


def test_vectorised_positions_match_the_trajectory(planner: MotionPlanner):
    from rpgrip.host.motion import trajectory_positions

    plan = planner.plan(np.array(HOME_Q), np.array(HOME_Q) + 0.3)
    traj = plan.trajectory
    t = np.concatenate([np.linspace(-0.1, traj.duration + 0.1, 777), traj.times])
    expected = np.array([traj.sample(float(x))[0] for x in t])
    assert np.allclose(trajectory_positions(traj, t), expected, atol=1e-12)


def test_the_target_is_avoided_on_transits_but_not_reached_into(arm: ArmModel):
    """With a target set (the box round the object's cloud), a hand pose inside it
    is refused by the transit checker and accepted by the target checker (the line
    in, the grasp's IK, the lift); cleared, both are the scene's checker again."""
    from rpgrip.planner.execution import object_obstacle

    motion = Arm(None, model=arm, obstacles=OBSTACLES)  # type: ignore[arg-type]
    cloud = np.random.default_rng(0).uniform([0.0, -0.05, 0.01], [0.05, 0.0, 0.06], (500, 3))
    target = object_obstacle(cloud)
    assert target.shape == "box" and target.size[2] == pytest.approx(0.07, abs=5e-4)
    motion.set_target(target)
    assert motion.obstacles[-1] == target and len(motion.obstacles) == len(OBSTACLES) + 1
    grasp = np.eye(4)
    grasp[:3, :3] = np.diag([1.0, -1.0, -1.0])  # palm down, fingers 14 cm below it
    grasp[:3, 3] = [0.025, -0.025, 0.17]  # the open fingertips inside the box
    q_in = arm.ik(grasp, GRASP_FRAME, seed=np.array(HOME_Q), accept=motion.target_checker.is_valid)
    assert not motion.checker.is_valid(q_in) and motion.target_checker.is_valid(q_in)
    motion.set_target(None)
    assert motion.target_checker is motion.checker and motion.checker.is_valid(q_in)
    with pytest.raises(PlannerError):
        object_obstacle(np.full((3, 3), np.nan))


def test_a_grasp_out_of_reach_is_refused_without_trying_the_clearance_lifts(arm: ArmModel):
    """The lifts raise a grasp by millimetres to clear the table; a pose the IK
    misses by decimetres is out of reach raised too, so one IK (31 starts) decides."""
    from rpgrip.planner.execution import CLEARANCE_LIFTS, reachable

    class Parked(Arm):
        q = property(lambda self: np.array(HOME_Q))  # the arm at rest: no driver needed

    motion = Parked(None, model=arm, obstacles=OBSTACLES)  # type: ignore[arg-type]
    calls: list[float] = []
    real_ik = arm.ik

    def counting_ik(pose, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(float(np.asarray(pose)[2, 3]))
        return real_ik(pose, *args, **kwargs)

    far = np.eye(4)
    far[:3, :3] = np.diag([1.0, -1.0, -1.0])
    far[:3, 3] = [1.6, 0.0, 0.2]  # twice the arm's reach from its base
    try:
        arm.ik = counting_ik  # type: ignore[method-assign]
        with pytest.raises(PlanningFailed) as info:
            reachable(motion, far, np.zeros(N_JOINTS))
    finally:
        del arm.ik
    assert info.value.reason == "ik" and "residual" in str(info.value)
    assert len(calls) == 1 < len(CLEARANCE_LIFTS)
