"""Collision checking of the arm + gripper against the cell: coal through Pinocchio.

    checker = CollisionChecker(ArmModel(), scene_obstacles(get_scene("table_cage").elements))
    checker.is_valid(q)          # no collision (with `margin` of clearance)
    checker.collisions(q)        # [("lbr_iiwa_link_5", "cage_post_0"), ...] to say why

Robot meshes are replaced by their convex hulls (as pybullet collides STL meshes);
the obstacles are coal primitives built from the cell's obstacle data (`rpgrip.host.cell`), so the
planner and the simulator see the same cell. Pairs never checked (`disabled_pairs`):

- links on the same joint or on adjacent joints (parent and child);
- every pair inside the gripper: its joints `h_c` stay fixed while the arm moves, so
  those pairs cannot change (the gripper's own controller owns its self-contact);
- bodies fixed to the world (the arm's base) against obstacles (it stands on the table);
- pairs found in collision in nearly all random configurations (`always_threshold`).
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable, Sequence
from typing import Any

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rpgrip.host.arm_model import ARM_JOINT_NAMES, ArmModel
from rpgrip.host.cell import Obstacle
from rpgrip.host.threads import worker_threads


def _obstacle_geometry(ob: Obstacle) -> coal.CollisionGeometry:
    if ob.shape == "box":
        return coal.Box(*[float(s) for s in ob.size])
    if ob.shape == "cylinder":
        r, h = ob.size
        return coal.Cylinder(float(r), float(h))
    if ob.shape == "sphere":
        return coal.Sphere(float(ob.size[0]))
    raise ValueError(f"obstacle {ob.name}: shape {ob.shape!r} is not known")


# Per arm model: (candidate pairs, h_c, samples, threshold, seed) -> the pairs found
# in collision in nearly all random configurations. A trial builds a checker for
# every obstacle set (with and without the target, the reconfiguration's sets)
# at one h_c; the probe is the same for all of them.
_ALWAYS: weakref.WeakKeyDictionary[ArmModel, dict[Any, frozenset[tuple[str, str]]]] = (
    weakref.WeakKeyDictionary()
)


def _always_colliding(
    arm: ArmModel,
    gm: pin.GeometryModel,
    candidates: Sequence[tuple[int, int]],
    h_c: NDArray[np.float64] | None,
    samples: int,
    threshold: float,
    seed: int,
) -> frozenset[tuple[str, str]]:
    """The candidate self pairs in collision in at least `threshold` of `samples`
    random arm configurations (seeded), computed once per arm model and inputs."""
    names = tuple((gm.geometryObjects[i].name, gm.geometryObjects[j].name) for i, j in candidates)
    key = (names, None if h_c is None else h_c.tobytes(), samples, threshold, seed)
    memo = _ALWAYS.setdefault(arm, {})
    if key not in memo:
        model = arm.model
        probe = pin.GeometryModel(gm)
        probe.removeAllCollisionPairs()
        for i, j in candidates:
            probe.addCollisionPair(pin.CollisionPair(i, j))
        pdata = pin.GeometryData(probe)
        rng = np.random.default_rng(seed)
        hits = np.zeros(len(probe.collisionPairs))
        for _ in range(samples):
            full = arm.configuration(arm.random_q(rng), h_c)
            pin.updateGeometryPlacements(model, arm.data, probe, pdata, full)
            for k in range(len(probe.collisionPairs)):
                hits[k] += pin.computeCollision(probe, pdata, k)
        memo[key] = frozenset(
            _key(*pair) for pair, n in zip(names, hits, strict=True) if n >= threshold * samples
        )
    return memo[key]


class CollisionChecker:
    """Arm + gripper against obstacles and itself, for arm joints q (7) at fixed h_c."""

    def __init__(
        self,
        arm: ArmModel,
        obstacles: Iterable[Obstacle] = (),
        *,
        h_c: ArrayLike | None = None,
        margin: float = 0.005,
        disabled_pairs: Sequence[tuple[str, str]] = (),
        always_samples: int = 200,
        always_threshold: float = 0.95,
        seed: int = 0,
    ) -> None:
        self.arm = arm
        self.margin = float(margin)
        self.h_c = None if h_c is None else np.asarray(h_c, dtype=float).copy()
        model = arm.model
        gm = pin.GeometryModel()
        for g in arm.geometry.geometryObjects:
            geom = g.geometry
            if isinstance(geom, coal.BVHModelBase):
                if geom.convex is None:  # once per arm model: the same hull every time
                    geom.buildConvexHull(True, "Qt")
                geom = geom.convex
            gm.addGeometryObject(pin.GeometryObject(g.name, g.parentJoint, g.parentFrame,
                                                    g.placement, geom))  # fmt: skip
        self.robot_names = tuple(g.name for g in gm.geometryObjects)
        self.obstacles = list(obstacles)
        for ob in self.obstacles:
            gm.addGeometryObject(
                pin.GeometryObject(ob.name, 0, 0, _se3(ob.pose.matrix), _obstacle_geometry(ob))
            )
        self.geometry = gm
        self._link_of = {
            g.name: model.frames[g.parentFrame].name
            for g in gm.geometryObjects[: len(self.robot_names)]
        }
        arm_joints = {model.getJointId(n) for n in ARM_JOINT_NAMES}
        last_arm = max(arm_joints)
        n_robot = len(self.robot_names)
        disabled: set[tuple[str, str]] = {_key(*p) for p in disabled_pairs}
        candidates: list[tuple[int, int]] = []
        for i in range(n_robot):
            gi = gm.geometryObjects[i]
            for j in range(i + 1, n_robot):
                gj = gm.geometryObjects[j]
                a, b = gi.parentJoint, gj.parentJoint
                key = _key(gi.name, gj.name)
                if (
                    a == b
                    or model.parents[a] == b
                    or model.parents[b] == a
                    or (a >= last_arm and b >= last_arm)
                ):
                    disabled.add(key)
                if key not in disabled:
                    candidates.append((i, j))
            for k in range(n_robot, gm.ngeoms):
                if gi.parentJoint == 0:
                    disabled.add(_key(gi.name, gm.geometryObjects[k].name))
                else:
                    gm.addCollisionPair(pin.CollisionPair(i, k))
        # Self pairs that collide almost always (meshes that overlap at the joints).
        if candidates and always_samples > 0:
            always = _always_colliding(arm, gm, candidates, self.h_c, always_samples,
                                       always_threshold, seed)  # fmt: skip
            for i, j in candidates:
                key = _key(gm.geometryObjects[i].name, gm.geometryObjects[j].name)
                if key in always:
                    disabled.add(key)
                else:
                    gm.addCollisionPair(pin.CollisionPair(i, j))
        self.disabled_pairs: tuple[tuple[str, str], ...] = tuple(sorted(disabled))
        self.data = pin.GeometryData(gm)
        for req in self.data.collisionRequests:
            req.security_margin = self.margin
        # Broad phase (AABB tree) in front of the narrow phase: ~5x faster per check.
        self._bp_data = pin.GeometryData(gm)
        for req in self._bp_data.collisionRequests:
            req.security_margin = self.margin
        self._broad = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(
            arm.model, gm, self._bp_data
        )
        self._pool: Any = None
        self._full = arm.configuration(np.zeros(len(arm.lower)), self.h_c)
        self.checks = 0

    @property
    def n_pairs(self) -> int:
        return len(self.geometry.collisionPairs)

    def _update(self, q: ArrayLike) -> None:
        full = self.arm.configuration(q, self.h_c)
        pin.updateGeometryPlacements(self.arm.model, self.arm.data, self.geometry, self.data, full)

    def is_valid(self, q: ArrayLike) -> bool:
        """Within the joint limits and no enabled pair closer than `margin`."""
        self.checks += 1
        if not self.arm.within_limits(q):
            return False
        full = self.arm.configuration(q, self.h_c)
        return not pin.computeCollisions(self.arm.model, self.arm.data, self._broad, full, True)

    def collision_free(self, q: Any) -> bool:
        """`is_valid` without the limit check, for callers whose samples are
        inside the limits by construction (the planner's state space): faster."""
        self.checks += 1
        full = self._full
        full[self.arm._arm_idx] = q
        return not pin.computeCollisions(self.arm.model, self.arm.data, self._broad, full, True)

    def valid_batch(self, qs: ArrayLike, threads: int = 4) -> NDArray[np.bool_]:
        """`is_valid` for many configurations (N, 7) at once, in C++ (a pool of
        broad-phase managers, `threads` at a time)."""
        qa = np.atleast_2d(np.asarray(qs, dtype=float))
        if len(qa) == 0:
            return np.zeros(0, dtype=bool)
        threads = max(1, min(threads, worker_threads()))
        if self._pool is None or self._pool.size() < threads:
            pool = pin.BroadPhaseManagerPool_DynamicAABBTreeCollisionManager(
                self.arm.model, self.geometry, threads
            )
            for gd in pool.getGeometryDatas():
                for req in gd.collisionRequests:
                    req.security_margin = self.margin
            self._pool = pool
        full = np.repeat(self.arm.configuration(qa[0], self.h_c)[:, None], len(qa), axis=1)
        full[self.arm._arm_idx, :] = qa.T
        hit = np.asarray(
            pin.computeCollisionsInParallel(threads, self._pool, full, True, False), dtype=bool
        )
        inside = ((qa >= self.arm.lower - 1e-9) & (qa <= self.arm.upper + 1e-9)).all(axis=1)
        self.checks += len(qa)
        return np.asarray(inside & ~hit, dtype=np.bool_)

    def collisions(self, q: ArrayLike) -> list[tuple[str, str]]:
        """Every enabled pair in collision (closer than `margin`), by geometry name."""
        self._update(q)
        out = []
        for k, cp in enumerate(self.geometry.collisionPairs):
            if pin.computeCollision(self.geometry, self.data, k):
                out.append(
                    (
                        self.geometry.geometryObjects[cp.first].name,
                        self.geometry.geometryObjects[cp.second].name,
                    )
                )
        return out

    def describe(self, q: ArrayLike) -> str:
        """Why q is invalid, in words ('' when it is valid)."""
        qa = np.asarray(q, dtype=float)
        if not self.arm.within_limits(qa):
            bad = np.flatnonzero((qa < self.arm.lower) | (qa > self.arm.upper))
            return f"outside the joint limits at joints {bad.tolist()}"
        pairs = self.collisions(qa)
        if not pairs:
            return ""
        shown = ", ".join(f"{a} vs {b}" for a, b in pairs[:4])
        more = f" and {len(pairs) - 4} more" if len(pairs) > 4 else ""
        return f"in collision (margin {self.margin * 1000:.0f} mm): {shown}{more}"


def _key(a: str, b: str) -> tuple[str, str]:
    return (a, b) if a <= b else (b, a)


def _se3(m: np.ndarray) -> pin.SE3:
    return pin.SE3(
        np.asarray(m[:3, :3], dtype=float).copy(), np.asarray(m[:3, 3], dtype=float).copy()
    )


__all__ = ["CollisionChecker"]
