"""Grasp generation and optimisation (paper eq. 6) and the configuration model C^g.

A trained grasp g holds the contact models of its touching links (eq. 4), the
configuration model C^g (a diagonal Gaussian around the demonstrated h_c, with
the RP and flexion joints clipped to the spec's limits) and the motor command
to replay. On a new object (its surface features), for every trained grasp the
query densities Q_i (eq. 5) of its links are built; then

1. seeds: a trained grasp g (uniform), one of its links i (uniform), a kernel
   centre of Q_i as the pose s_i of that link (the kernels are i.i.d. draws of
   Q_i), and h_c ~ C^g; the wrist is h_w = s_i (palm_T_i(h_c))^-1. Many more
   seeds are drawn than annealed (`seed_pool`); each grasp's best by contact and
   configuration go on (Golem's 10k-50k seeds, at the cost of a cheap screen);
2. the objective (log of the product of eq. 6; scored per link, below)

       J(h_w, h_c) = sum_i max(log Q_i(h_w o palm_T_i(h_c)), floor_i)
                     + log C^g(h_c) + log W(h_w, h_c)

   (floor_i: far below any kernel's peak, so a link off its density costs a
   bounded amount instead of -inf, and annealing moves can still recover).
   What is annealed and ranked is the score, J with its contact term as
   evidence: sum_i(...) * sqrt(n_mean / n_g) (n_g: the grasp's contact models,
   n_mean: their mean over the grasps). A sum of n_g link terms spreads as
   sqrt(n_g), so this compares grasps of different link counts on the scale of
   their evidence. Eq. 6's raw product favours whichever grasp has most links
   (each log Q_i of a touching link is positive): the five-link cup wall pinch
   outranked the racquetball envelope and the mug rim pinch on their own
   training clouds. The mean per link (n_mean / n_g) favours the fewest: the
   best of many candidates of a two-link grasp lies far above its typical fit,
   and the converging pinch, modelled on its two fingertips alone, ranked
   first on 11 of the 20 test objects, fruit and cups among them. (Scaling all
   of J, as this module once did, multiplies the configuration term too, ~20
   nats for every grasp, and lets a one-link grasp win.) Candidates carry
   both. The enclosure rule below is what stops an envelope (or a pinch) from
   being placed over an object;
3. staged simulated annealing over all samples at once (numpy batches):
   Metropolis moves of h_w position, h_w orientation (about the palm origin)
   and h_c, with a temperature and step sizes falling geometrically; at the end
   of each stage only the best `keep` fraction of each grasp's samples (by the
   best state each has reached) goes on: grasps are compared in the final
   ranking only, not while their samples still climb. The best score over the
   stages is monotone;
4. rank (by score), optional arm feasibility filter (h_w) -> bool, the top K, distinct:
   a candidate within 1 cm and 20 degrees of a better one of its grasp is left
   out (the arm reaches all copies of a peak or none).

With an enclosure check (`rpgrip.planner.enclosure`), samples are constrained:
the open hand's approach must not land a finger on the object, and a grasp whose
demonstration set an enclosure depth must take the object as deep between the
open fingers as the demonstration did, or the closing fingers pass over it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from rpgrip.host.motor_command import MotorCommand
from rpgrip.host.spec import (
    DEFAULT_SPEC,
    DEG,
    N_FINGERS,
    N_JOINTS,
    GripperSpec,
)
from rpgrip.host.spec import joint_limits as spec_joint_limits
from rpgrip.planner.collision_model import SoftCollisionModel
from rpgrip.planner.contact_model import GraspContactModels, learn_contact_models
from rpgrip.planner.density import PoseDensityStack
from rpgrip.planner.enclosure import DEFAULT_TOLERANCE as DEFAULT_ENCLOSURE_TOLERANCE
from rpgrip.planner.enclosure import EnclosureCheck
from rpgrip.planner.errors import PlannerError
from rpgrip.planner.features import SurfaceFeatures
from rpgrip.planner.hand import HandModel
from rpgrip.planner.query import (
    QueryDensity,
    QueryError,
    poses_to_pq,
    pq_to_poses,
    query_density,
    rotation_quaternions,
)

FloatArray = NDArray[np.float64]

DEFAULT_CONFIG_SIGMA = 5.0 * DEG  # rad, C^g spread per joint
DEFAULT_QUERY_KERNELS = 2000  # per link (FACTS: 5k-15k; fewer keeps a query fast)
# Kernels within this joint (position, orientation) distance count in log Q_i:
# at 4, log Q_i is within 0.07 nats of the position-ball (3 sigma_p) sum for 99 %
# of poses near the density (measured on the tests' object), 3-5x faster.
DEFAULT_CUTOFF = 4.0
DEFAULT_SAMPLES = 1000  # samples annealed (Golem: 10k-50k; fewer here, numpy on one core)
# Seeds drawn and screened by their contact and configuration terms (no collision
# term: a tenth of an annealing step's cost per seed), the enclosure rule checked
# on a shortlist only; the best DEFAULT_SAMPLES, the same share of every grasp's,
# are annealed. A seed puts one link on a kernel and lands the others where h_c
# puts them, so most seeds miss: with 1000 seeds and no screen, the racquetball
# envelope was not found on its own training cloud (-13 nats against 30 at the
# demonstrated pose).
DEFAULT_SEED_POOL = 8000
SCREEN_NEAREST = 8  # kernels per link term in the screen (a lower bound of log Q_i)
# Ranked candidates of one grasp closer than this are one option: the top K
# holds distinct ones (annealing leaves clusters of near-copies of a peak, and
# when the arm cannot reach one it reaches none of its copies).
DISTINCT_POSITION = 0.01  # m
DISTINCT_ANGLE = 20.0 * DEG  # rad
DEFAULT_STAGES = 3
DEFAULT_STEPS = 20  # annealing steps per stage
DEFAULT_KEEP = 0.1  # top fraction kept per stage (Golem: top 10 %)
DEFAULT_TOP_K = 10
DEFAULT_COLLISION_SPACING = 0.015  # m, hand surface points for the collision term
_UNENCLOSED_PENALTY = 1e9  # ranks a sample breaking the enclosure rule after all that keep it
DEFAULT_HALVE_EVERY: int | None = 5  # successive halving in a stage (generate_grasps): 2x fewer
# stage-1 evaluations; best objective on the bench queries 27.0 vs 26.9 without
FLOOR_MARGIN = 30.0  # nats below the lowest sampled kernel peak: floor of a link term


def pose_error(a: FloatArray, b: FloatArray) -> tuple[float, float]:
    """Distance (m) and angle (rad) between two poses (4x4)."""
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), float(np.arccos(np.clip(cos, -1.0, 1.0)))


def _near(a: FloatArray, b: FloatArray) -> bool:
    """Two wrist poses of one grasp that the arm would take as the same: within
    DISTINCT_POSITION and DISTINCT_ANGLE of each other."""
    distance, angle = pose_error(a, b)
    return distance < DISTINCT_POSITION and angle < DISTINCT_ANGLE


class GraspOptimisationError(PlannerError):
    """Grasp generation cannot run with the given arguments or models."""


class NoFeasibleGraspError(GraspOptimisationError):
    """No candidate grasp is left: none matched the object, or the feasibility filter
    (arm reach, scene collisions) rejected all. Move the object, or add grasps."""


def joint_limits(spec: GripperSpec = DEFAULT_SPEC) -> tuple[FloatArray, FloatArray]:
    """Lower and upper limits (14,) of h_c (from `rpgrip.host.spec`)."""
    return spec_joint_limits(spec)


@dataclass(frozen=True)
class ConfigurationModel:
    """C^g: N(h_c | mean, diag(sigma^2)) restricted to the joint limits."""

    mean: FloatArray
    sigma: FloatArray
    lower: FloatArray
    upper: FloatArray

    @classmethod
    def around(
        cls,
        h_c: ArrayLike,
        sigma: float | ArrayLike = DEFAULT_CONFIG_SIGMA,
        spec: GripperSpec = DEFAULT_SPEC,
    ) -> ConfigurationModel:
        hc = np.asarray(h_c, dtype=np.float64).reshape(-1)
        if hc.shape != (N_JOINTS,) or not np.isfinite(hc).all():
            raise GraspOptimisationError(f"h_c must be {N_JOINTS} finite numbers, got {hc.shape}")
        sg = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (N_JOINTS,)).copy()
        if not (np.isfinite(sg).all() and (sg > 0).all()):
            raise GraspOptimisationError(f"C^g sigma must be positive and finite, got {sigma!r}")
        lo, hi = joint_limits(spec)
        return cls(np.clip(hc, lo, hi), sg, lo, hi)

    def clip(self, h_c: FloatArray) -> FloatArray:
        return np.asarray(np.clip(h_c, self.lower, self.upper))

    def sample(self, n: int, rng: np.random.Generator) -> FloatArray:
        """n configurations (n, 14), clipped to the limits."""
        return self.clip(self.mean + rng.normal(size=(n, N_JOINTS)) * self.sigma)

    def log_likelihood(self, h_c: ArrayLike) -> FloatArray:
        """log C^g at h_c (..., 14) -> (...); -inf outside the limits."""
        hc = np.asarray(h_c, dtype=np.float64)
        z = (hc - self.mean) / self.sigma
        ll = (
            -0.5 * (z**2).sum(axis=-1)
            - np.log(self.sigma).sum()
            - 0.5 * N_JOINTS * np.log(2 * np.pi)
        )
        inside = ((hc >= self.lower - 1e-9) & (hc <= self.upper + 1e-9)).all(axis=-1)
        return np.asarray(np.where(inside, ll, -np.inf))


@dataclass(frozen=True)
class TrainedGrasp:
    """One learned grasp: contact models, C^g, the motor command, a name, and how
    deep the object sat between the open fingers in its demonstration
    (`rpgrip.planner.enclosure`; None: no depth rule), and which fingers were
    inside the object's outline there (a thumb in a cup: `EnclosureCheck.inside`)."""

    contacts: GraspContactModels
    config: ConfigurationModel
    motor: MotorCommand
    name: str = "grasp"
    enclosure: float | None = None  # m
    inside: tuple[int, ...] = ()  # fingers inside the object's outline


def learn_grasp(
    features: SurfaceFeatures,
    h_w: ArrayLike,
    h_c: ArrayLike,
    hand: HandModel,
    motor: MotorCommand,
    *,
    name: str = "grasp",
    config_sigma: float | ArrayLike = DEFAULT_CONFIG_SIGMA,
) -> TrainedGrasp:
    """A trained grasp from a demonstration's features and hand pose (h_w, h_c)."""
    contacts = learn_contact_models(features, hand.world_link_poses(h_w, h_c), hand)
    return TrainedGrasp(
        contacts, ConfigurationModel.around(h_c, config_sigma, hand.spec), motor, name
    )


@dataclass(frozen=True)
class GraspCandidate:
    """A ranked grasp: poses, its likelihood terms (log), and what to execute."""

    grasp: int  # index into the trained grasps
    name: str
    h_w: FloatArray  # (4, 4)
    h_c: FloatArray  # (14,)
    log_likelihood: float  # log of eq. 6's product: log_contact + log_config + log_collision
    log_contact: float  # sum over links of log Q_i (floored)
    log_config: float
    log_collision: float
    link_log_q: dict[str, float]
    motor: MotorCommand
    enclosure: float = float("nan")  # m, its enclosure depth (nan: not checked)
    intrusion: float = float("nan")  # m, its open hand's sweep cut into the seen surface
    clearance: float = float("nan")  # m, its open hand over the support (inf: none known)
    score: float = float("nan")  # what ranked it: log_contact weighed by links + the rest


@dataclass
class OptimisationReport:
    """Per stage: the population size, steps run, best objective so far, and time."""

    samples: list[int] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    best: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    stage_evaluations: list[int] = field(default_factory=list)
    seeds: int = 0  # seeds drawn and screened (the best `samples[0]` annealed)
    seed_best: float = -np.inf
    seed_median: float = -np.inf  # of the annealed seeds' objective: how good a start
    query_seconds: float = 0.0
    features_seconds: float = 0.0  # set by `model.plan_grasps`
    enclosing: int = -1  # final samples meeting the enclosure rule (-1: no rule given)

    @property
    def evaluations(self) -> int:
        """Objective evaluations of the annealing (successive halving included)."""
        return int(sum(self.stage_evaluations))


@dataclass
class _Query:
    link: int
    name: str
    density: QueryDensity
    floor: float
    cutoff: float
    stack: PoseDensityStack  # of all query densities; this one is `index` in it
    index: int

    def log_q(self, poses: FloatArray) -> FloatArray:
        """log Q_i at poses (M,4,4), kernels within `cutoff` in the joint position and
        orientation metric only (`ObjectDensity.log_pose_density`; -inf if none)."""
        p, q = poses_to_pq(poses)
        which = np.full(p.shape[0], self.index, dtype=np.intp)
        return self.stack.log_density(p, q, which, cutoff=self.cutoff)


def _inverse(t: FloatArray) -> FloatArray:
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


class _Objective:
    """Batched J(h_w, h_c) for the samples of all grasps.

    All query densities sit in one `PoseDensityStack`: the contact term of a step
    is one KD-tree query over every (sample, link with a query density) pair, not
    one per grasp and link (~50 small queries, a third of a query's time)."""

    def __init__(
        self,
        grasps: Sequence[TrainedGrasp],
        queries: list[list[_Query]],
        hand: HandModel,
        collision: SoftCollisionModel | None,
        collision_hand: HandModel,
    ) -> None:
        self.grasps, self.queries, self.hand = grasps, queries, hand
        self.collision, self.collision_hand = collision, collision_hand
        flat = [qu for qs in queries for qu in qs]
        self.stack = flat[0].stack if flat else None
        self.cutoff = flat[0].cutoff if flat else DEFAULT_CUTOFF
        width = max(1, max(len(qs) for qs in queries))
        shape = (len(queries), width)
        self.q_link = np.zeros(shape, dtype=np.intp)
        self.q_id = np.zeros(shape, dtype=np.intp)
        self.q_floor = np.full(shape, -np.inf)
        self.q_valid = np.zeros(shape, dtype=bool)
        links = np.array([max(1, len(tg.contacts.models)) for tg in grasps], dtype=np.float64)
        self.contact_weight = np.sqrt(links.mean() / links)  # per grasp (module docstring)
        for gi, qs in enumerate(queries):
            for c, qu in enumerate(qs):
                self.q_link[gi, c], self.q_id[gi, c] = qu.link, qu.index
                self.q_floor[gi, c], self.q_valid[gi, c] = qu.floor, True

    def contact(
        self, g: NDArray[np.intp], links: FloatArray, nearest: int | None = None
    ) -> FloatArray:
        """sum_i max(log Q_i, floor_i) per sample (M,): links (M, L, 4, 4). With
        `nearest`, each log Q_i counts only that many nearest kernels (a lower
        bound; `PoseDensityStack.log_density`)."""
        m = g.shape[0]
        s, c = np.nonzero(self.q_valid[g])
        if self.stack is None or not s.size:
            return np.zeros(m)
        gs = g[s]
        poses = links[s, self.q_link[gs, c]]  # (P, 4, 4)
        ll = self.stack.log_density(
            poses[:, :3, 3],
            rotation_quaternions(poses[:, :3, :3]),
            self.q_id[gs, c],
            cutoff=self.cutoff,
            nearest=nearest,
        )
        ll = np.maximum(ll, self.q_floor[gs, c])
        return np.asarray(np.bincount(s, weights=ll, minlength=m))

    def config(self, g: NDArray[np.intp], h_c: FloatArray) -> FloatArray:
        """log C^g(h_c) per sample (M,)."""
        out = np.zeros(g.shape[0])
        for gi in np.unique(g):
            sel = np.flatnonzero(g == gi)
            out[sel] = self.grasps[gi].config.log_likelihood(h_c[sel])
        return out

    def terms(
        self,
        g: NDArray[np.intp],
        h_w: FloatArray,
        h_c: FloatArray,
        *,
        reject_below: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(total, contact, config, collision) per sample (M,); total is the score
        (the contact term weighed by the grasp's links, module docstring). With `reject_below`
        (M,), samples whose score without the collision term is already below it
        (that term is <= 0) get collision -inf instead of being evaluated: the
        optimiser would reject them anyway (half of the objective's time)."""
        m = g.shape[0]
        links = self.hand.world_link_poses(h_w, h_c)  # (M, L, 4, 4)
        config = self.config(g, h_c)
        contact = self.contact(g, links)
        scaled = contact * self.contact_weight[g]
        coll = np.zeros(m)
        if self.collision is not None:
            rows = np.arange(m)
            if reject_below is not None:
                part = scaled + config
                # A margin for rounding: skip only clear rejections.
                skip = part < reject_below - 1e-9 * (1.0 + np.abs(reject_below))
                coll[skip] = -np.inf
                rows = np.flatnonzero(~skip)
            if rows.size:
                pen = self.collision.link_penalties_fast(self.collision_hand, links[rows])
                coll[rows] = -self.collision.gamma * pen.sum(axis=-1)
        return scaled + config + coll, contact, config, coll

    def link_terms(self, gi: int, h_w: FloatArray, h_c: FloatArray) -> dict[str, float]:
        links = self.hand.world_link_poses(h_w[None], h_c[None])[0]
        return {
            qu.name: float(np.maximum(qu.log_q(links[qu.link][None])[0], qu.floor))
            for qu in self.queries[gi]
        }


def _draw_seeds(
    grasps: Sequence[TrainedGrasp],
    queries: list[list[_Query]],
    usable: NDArray[np.bool_],
    hand: HandModel,
    n: int,
    rng: np.random.Generator,
) -> tuple[NDArray[np.intp], FloatArray, FloatArray]:
    """n seeds (grasp, h_w, h_c): a usable grasp (uniform), one of its links with a
    query density (uniform) put on one of that density's kernels, h_c ~ C^g."""
    g = rng.choice(np.flatnonzero(usable), size=n).astype(np.intp)
    h_c = np.empty((n, N_JOINTS))
    h_w = np.empty((n, 4, 4))
    for gi in np.unique(g):
        sel = np.flatnonzero(g == gi)
        h_c[sel] = grasps[gi].config.sample(sel.size, rng)
        which = rng.integers(len(queries[gi]), size=sel.size)
        palm_t_link = hand.link_poses(h_c[sel])  # (n, L, 4, 4)
        for k, qu in enumerate(queries[gi]):
            sk = np.flatnonzero(which == k)
            if not sk.size:
                continue
            kk = rng.integers(len(qu.density), size=sk.size)
            s = pq_to_poses(qu.density.density.p[kk], qu.density.density.q[kk])
            h_w[sel[sk]] = s @ _inverse(palm_t_link[sk, qu.link])
    return g, h_w, h_c


def _best_per_grasp(g: NDArray[np.intp], score: FloatArray, n: int) -> NDArray[np.intp]:
    """Rows of the n best seeds, each grasp keeping the same share n / len(g) of its
    own (best first): a grasp whose seeds score low on this object still gets its
    annealing samples (only the final ranking compares grasps)."""
    rows = []
    for gi in np.unique(g):
        sel = np.flatnonzero(g == gi)
        quota = max(1, round(sel.size * n / g.shape[0]))
        rows.append(sel[np.argsort(-score[sel], kind="stable")[:quota]])
    out = np.concatenate(rows)
    return np.sort(out[np.argsort(-score[out], kind="stable")[:n]])


def _cull(
    g: NDArray[np.intp], key: FloatArray, n: int
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The n samples that go on (best first) and the rows dropped: each grasp keeps
    its share of its own best (`_best_per_grasp`). A cull across grasps let the
    grasps whose seeds start near a peak crowd out those that climb to a higher
    one: on the plum's cloud, with all eight grasps annealed together, the plum
    envelope's samples were all dropped by the first halving (its best alone:
    83 against the ball envelope's 53)."""
    kept = _best_per_grasp(g, key, n)
    kept = kept[np.argsort(-key[kept], kind="stable")]
    dropped = np.setdiff1d(np.arange(g.shape[0]), kept, assume_unique=True)
    return kept, dropped


def _small_rotations(n: int, sigma: float, rng: np.random.Generator) -> FloatArray:
    return np.asarray(Rotation.from_rotvec(rng.normal(scale=sigma, size=(n, 3))).as_matrix())


def generate_grasps(
    grasps: Sequence[TrainedGrasp],
    features: SurfaceFeatures,
    hand: HandModel,
    rng: np.random.Generator,
    *,
    collision: SoftCollisionModel | bool | None = True,
    n_samples: int = DEFAULT_SAMPLES,
    seed_pool: int = DEFAULT_SEED_POOL,
    stages: int = DEFAULT_STAGES,
    steps: int = DEFAULT_STEPS,
    keep: float = DEFAULT_KEEP,
    top_k: int = DEFAULT_TOP_K,
    query_kernels: int = DEFAULT_QUERY_KERNELS,
    cutoff: float = DEFAULT_CUTOFF,
    position_step: tuple[float, float] = (0.004, 0.0005),
    rotation_step: tuple[float, float] = (6.0 * DEG, 0.5 * DEG),
    config_step: tuple[float, float] = (4.0 * DEG, 0.5 * DEG),
    temperature: tuple[float, float] = (5.0, 0.2),
    feasible: Callable[[FloatArray], bool] | None = None,
    collision_spacing: float = DEFAULT_COLLISION_SPACING,
    report: OptimisationReport | None = None,
    halve_every: int | None = DEFAULT_HALVE_EVERY,
    enclosure: EnclosureCheck | None = None,
    enclosure_tolerance: float = DEFAULT_ENCLOSURE_TOLERANCE,
) -> list[GraspCandidate]:
    """Ranked grasps (best first, at most top_k) for a test object's features.

    collision: True builds the soft collision model (eq. 7) from the features,
    a SoftCollisionModel uses that one, False/None leaves the term out.
    feasible(h_w) -> bool filters the ranked candidates (arm reach, scene);
    `report` (if given) is filled with per-stage figures. seed_pool: seeds drawn,
    of which n_samples are annealed, the same share of each grasp's: the best by
    contact + configuration, those meeting the enclosure rule first (a pool of at
    most n_samples: all of them). halve_every: in every
    stage but the last, after each `halve_every` steps only the better half of
    each grasp's samples (by the best state reached) goes on, never fewer than
    the stage keeps at its end (successive halving: hopeless samples stop
    costing steps); None: off.
    enclosure: the object cloud's check; then a sample is returned only if its open
    hand's approach cuts the seen surface at most `enclosure.max_intrusion`, it
    ends at least `enclosure.min_clearance` above the support, some seen point
    lies between its fingers and, for a grasp that learned an enclosure depth,
    it reaches that depth less `enclosure_tolerance` (m) and a grasp's fingers
    that were inside the object's outline are inside it: one that meets the
    rule may not anneal out of it, and in every ranking one that does not comes
    after all that do (a constraint, like arm reach: eq. 6's values are unchanged).
    """
    if not grasps:
        raise GraspOptimisationError("no trained grasps given")
    if halve_every is not None and halve_every < 1:
        raise GraspOptimisationError(f"halve_every must be >= 1 or None, got {halve_every}")
    if n_samples < 1 or stages < 1 or steps < 0 or top_k < 1 or not 0 < keep <= 1:
        raise GraspOptimisationError(
            f"bad optimiser settings: n_samples={n_samples}, stages={stages}, steps={steps}, "
            f"keep={keep}, top_k={top_k}"
        )
    rep = report if report is not None else OptimisationReport()
    t0 = time.perf_counter()
    built: list[list[tuple[int, str, QueryDensity]]] = []
    for tg in grasps:
        qds = []
        for cm in tg.contacts.models:
            try:
                qds.append((cm.link, cm.name, query_density(cm, features, rng, n=query_kernels)))
            except QueryError:
                continue
        built.append(qds)
    flat = [qd for qds in built for _, _, qd in qds]
    if not flat:
        raise NoFeasibleGraspError(
            "no trained grasp has a link whose contact model matches the object's curvatures"
        )
    stack = PoseDensityStack([qd.density for qd in flat])
    # Floors: the lowest log Q_i at its first 200 kernels (all densities in one query).
    head = [np.arange(min(200, len(qd))) for qd in flat]
    which = np.concatenate([np.full(h.size, i, dtype=np.intp) for i, h in enumerate(head)])
    peak = stack.log_density(
        np.vstack([qd.density.p[h] for qd, h in zip(flat, head, strict=True)]),
        np.vstack([qd.density.q[h] for qd, h in zip(flat, head, strict=True)]),
        which,
        cutoff=cutoff,
    )
    low = np.minimum.reduceat(peak, np.concatenate([[0], np.cumsum([h.size for h in head])[:-1]]))
    queries: list[list[_Query]] = []
    k = 0
    for qds in built:
        qs = []
        for link, name, qd in qds:
            qs.append(_Query(link, name, qd, float(low[k]) - FLOOR_MARGIN, cutoff, stack, k))
            k += 1
        queries.append(qs)
    usable = np.array([bool(q) for q in queries])
    rep.query_seconds = time.perf_counter() - t0
    if collision is True:
        col: SoftCollisionModel | None = SoftCollisionModel.from_features(features)
    elif isinstance(collision, SoftCollisionModel):
        col = collision
    else:
        col = None
    col_hand = HandModel.from_spec(hand.spec, point_spacing=collision_spacing)
    obj = _Objective(grasps, queries, hand, col, col_hand)

    # The enclosure rule: per grasp the least depth (-inf: none), per sample
    # whether its current and its best state meet it.
    need = np.array(
        [-np.inf if tg.enclosure is None else tg.enclosure - enclosure_tolerance for tg in grasps]
    )

    # A finger inside the object's outline in a demonstration must be inside in a
    # planned grasp: per grasp which fingers, and whether it has any.
    inside_mask = np.zeros((len(grasps), N_FINGERS), dtype=bool)
    for k, tg in enumerate(grasps):
        inside_mask[k, list(tg.inside)] = True
    needs_inside: NDArray[np.bool_] = np.asarray(inside_mask.any(axis=1))

    def encloses(gi: NDArray[np.intp], poses: FloatArray, cfg: FloatArray) -> NDArray[np.bool_]:
        if enclosure is None:
            return np.ones(gi.shape[0], dtype=bool)
        out = enclosure.intrusion(poses, cfg) <= enclosure.max_intrusion
        out &= enclosure.clearance(poses, cfg) >= enclosure.min_clearance
        # A grasp with no depth of its own still takes the object between its
        # fingers: a pose with no seen point there closes beside the object.
        out[out] = enclosure.between(poses[out])
        deep = np.isfinite(need[gi]) & out
        if deep.any():
            out[deep] = enclosure.depth(poses[deep]) >= need[gi[deep]]
        held_in = needs_inside[gi] & out
        if held_in.any():
            rows = np.flatnonzero(held_in)
            flags = enclosure.inside(poses[rows], cfg[rows])
            out[rows] = np.all(flags | ~inside_mask[gi[rows]], axis=1)
        return out

    def rank_key(s_: FloatArray, ok_: NDArray[np.bool_]) -> FloatArray:
        return np.where(ok_, s_, s_ - _UNENCLOSED_PENALTY)

    # Seeds (eq. 6 sampling), screened to the n_samples annealed: per grasp a
    # shortlist of twice its share by contact + configuration, then its share of
    # those, the ones meeting the enclosure rule first (the rule costs more than
    # the screen's contact term, so it sees only the shortlist).
    ts = time.perf_counter()
    rep.seeds = max(seed_pool, n_samples)
    g, h_w, h_c = _draw_seeds(grasps, queries, usable, hand, rep.seeds, rng)
    if g.shape[0] > n_samples:
        links = hand.world_link_poses(h_w, h_c)
        screen = obj.contact(g, links, nearest=SCREEN_NEAREST) + obj.config(g, h_c)
        rows = _best_per_grasp(g, screen, min(g.shape[0], 2 * n_samples))
        meets = encloses(g[rows], h_w[rows], h_c[rows])
        key = np.where(meets, screen[rows], screen[rows] - _UNENCLOSED_PENALTY)
        rows = rows[_best_per_grasp(g[rows], key, n_samples)]
        g, h_w, h_c = g[rows], h_w[rows], h_c[rows]
    score = obj.terms(g, h_w, h_c)[0]
    rep.seed_best = float(score.max())
    rep.seed_median = float(np.median(score))
    best_w, best_c, best_s = h_w.copy(), h_c.copy(), score.copy()
    ok = encloses(g, h_w, h_c)
    best_ok = ok.copy()
    # Samples dropped on the way keep their best states: the ranking at the end
    # draws its distinct options from them too (the last stage holds only ~top_k).
    shelf: list[tuple[NDArray[np.intp], FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]] = []

    def shelve(rows: NDArray[np.intp]) -> None:
        if rows.size:
            shelf.append((g[rows], best_w[rows], best_c[rows], best_s[rows], best_ok[rows]))

    total_steps = max(1, stages * steps)
    k_step = 0

    def sched(pair: tuple[float, float], frac: float) -> float:
        return float(pair[0] * (pair[1] / pair[0]) ** frac)

    for stage in range(stages):
        n_keep = max(top_k, int(np.ceil(keep * g.shape[0])))
        n_start, n_evals = int(g.shape[0]), 0
        for step in range(steps):
            if halve_every and stage < stages - 1 and step and step % halve_every == 0:
                half = max(n_keep, (g.shape[0] + 1) // 2)
                if half < g.shape[0]:
                    order, dropped = _cull(g, rank_key(best_s, best_ok), half)
                    shelve(dropped)
                    g, h_w, h_c, score = g[order], h_w[order], h_c[order], score[order]
                    best_w, best_c, best_s = best_w[order], best_c[order], best_s[order]
                    ok, best_ok = ok[order], best_ok[order]
            frac = k_step / max(1, total_steps - 1)
            k_step += 1
            n = g.shape[0]
            nw = h_w.copy()
            nw[:, :3, 3] += rng.normal(scale=sched(position_step, frac), size=(n, 3))
            nw[:, :3, :3] = nw[:, :3, :3] @ _small_rotations(n, sched(rotation_step, frac), rng)
            nc = h_c + rng.normal(scale=sched(config_step, frac), size=h_c.shape)
            for gi in np.unique(g):
                sel = g == gi
                nc[sel] = grasps[gi].config.clip(nc[sel])
            temp = sched(temperature, frac)
            with np.errstate(divide="ignore"):
                log_u = np.log(rng.random(n))
            # Metropolis: accept iff log_u < (ns - score) / temp, i.e. ns > score +
            # temp log_u; a proposal below that before its collision term (<= 0)
            # is rejected whatever that term is, so it is not computed.
            with np.errstate(invalid="ignore"):
                ns = obj.terms(g, nw, nc, reject_below=score + temp * log_u)[0]
            n_evals += n
            with np.errstate(invalid="ignore", over="ignore"):
                accept = log_u < (ns - score) / temp
            accept &= np.isfinite(ns)
            if enclosure is not None:
                moved = np.flatnonzero(accept)
                new_ok = encloses(g[moved], nw[moved], nc[moved])
                stays = new_ok | ~ok[moved]  # a sample meeting the rule may not leave it
                accept[moved[~stays]] = False
                ok[moved[stays]] = new_ok[stays]
            h_w[accept], h_c[accept], score[accept] = nw[accept], nc[accept], ns[accept]
            better = np.where(ok == best_ok, score > best_s, ok)
            best_w[better], best_c[better], best_s[better] = h_w[better], h_c[better], score[better]
            best_ok[better] = ok[better]
        rep.samples.append(n_start)
        rep.steps.append(steps)
        rep.stage_evaluations.append(n_evals)
        rep.best.append(float(best_s.max()))
        rep.seconds.append(time.perf_counter() - ts)
        ts = time.perf_counter()
        if stage < stages - 1:
            order, dropped = _cull(g, rank_key(best_s, best_ok), n_keep)
            shelve(dropped)
            g, best_w, best_c, best_s = g[order], best_w[order], best_c[order], best_s[order]
            best_ok = best_ok[order]
            h_w, h_c, score, ok = best_w.copy(), best_c.copy(), best_s.copy(), best_ok.copy()

    rep.enclosing = (
        int(best_ok.sum()) if enclosure is not None else -1
    )  # final samples meeting the rule
    if shelf:
        g = np.concatenate([g, *(part[0] for part in shelf)])
        best_w = np.concatenate([best_w, *(part[1] for part in shelf)])
        best_c = np.concatenate([best_c, *(part[2] for part in shelf)])
        best_s = np.concatenate([best_s, *(part[3] for part in shelf)])
        best_ok = np.concatenate([best_ok, *(part[4] for part in shelf)])
    order = np.argsort(-rank_key(best_s, best_ok), kind="stable")
    kept: list[int] = []
    for i in order:
        if len(kept) >= top_k:
            break
        if not np.isfinite(best_s[i]) or not best_ok[i]:
            continue
        if any(g[j] == g[i] and _near(best_w[j], best_w[i]) for j in kept):
            continue  # the same grasp again: the ranks go to distinct options
        if feasible is not None and not feasible(best_w[i]):
            continue
        kept.append(int(i))
    rows = np.asarray(kept, dtype=np.intp)
    con = cfg = coll = np.zeros(0)
    if kept:
        _, con, cfg, coll = obj.terms(g[rows], best_w[rows], best_c[rows])
    depth = cut = clear = np.full(len(kept), np.nan)
    if enclosure is not None and kept:
        # The returned grasps' open-hand figures, in one vectorised call each.
        depth = enclosure.depth(best_w[kept])
        cut = enclosure.intrusion(best_w[kept], best_c[kept])
        clear = enclosure.clearance(best_w[kept], best_c[kept])
    out: list[GraspCandidate] = []
    for k, i in enumerate(kept):
        gi = int(g[i])
        out.append(
            GraspCandidate(
                grasp=gi,
                name=grasps[gi].name,
                h_w=best_w[i].copy(),
                h_c=best_c[i].copy(),
                log_likelihood=float(con[k] + cfg[k] + coll[k]),
                score=float(con[k] * obj.contact_weight[gi] + cfg[k] + coll[k]),
                log_contact=float(con[k]),
                log_config=float(cfg[k]),
                log_collision=float(coll[k]),
                link_log_q=obj.link_terms(gi, best_w[i], best_c[i]),
                motor=grasps[gi].motor,
                enclosure=float(depth[k]),
                intrusion=float(cut[k]),
                clearance=float(clear[k]),
            )
        )
    if not out and enclosure is not None and not best_ok.any():
        raise NoFeasibleGraspError(
            f"none of the {len(order)} optimised grasps takes the object between the open "
            "fingers as deep as its demonstration did: its approach would land a finger "
            "on the object or sink the open hand into the support"
        )
    if not out:
        raise NoFeasibleGraspError(
            f"none of the {len(order)} optimised grasps is feasible (arm reach / scene "
            "collisions): move the object into the arm's workspace or add grasps"
        )
    return out
