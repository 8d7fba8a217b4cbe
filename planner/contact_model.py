"""Contact receptive fields, contact mass and contact models (paper eq. 4, 8b).

Receptive field of link i at feature position p (d the distance from p to the
link's box surface, 0 inside; Golem's form, linear in d, d in metres):

    F_i(p) = exp(-lambda * d)   if d < delta,   0 otherwise,

with delta = 10 mm and lambda = 100 per metre by default (FACTS.md: 5-10 mm,
50-100), so a feature at the edge of the field weighs exp(-1).

Contact mass (eq. 8b) of link i: M_i = sum_j w_j F_i(v_j), with the object
density weights w_j (uniform 1/N by default). The kinaesthetic optimisation
maximises its sum over links.

Contact model (eq. 4) of link i: the kernel density over (u, r) with kernels at
u_ij = v_j^-1 o s_i (the link pose in the frame of feature j) and r_j, weights
w_j F_i(v_j) / Z; stored as an `ObjectDensity` whose "positions" and
"quaternions" are those of u. A link whose field holds fewer than
`min_support` effective features (sum_j F_i(v_j)) has no model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import chain

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rpgrip.host.threads import worker_threads
from rpgrip.planner.density import (
    DEFAULT_KAPPA,
    DEFAULT_SIGMA_P,
    DEFAULT_SIGMA_R,
    ObjectDensity,
)
from rpgrip.planner.errors import EmptyCloudError, PlannerError
from rpgrip.planner.features import SurfaceFeatures
from rpgrip.planner.hand import HandModel, box_signed_distance

FloatArray = NDArray[np.float64]

DEFAULT_DELTA = 0.010  # m, receptive field distance
DEFAULT_LAMBDA = 100.0  # 1/m
DEFAULT_MIN_SUPPORT = 3.0  # effective features (sum of F) for a link to get a model


class ContactModelError(PlannerError):
    """A contact model cannot be learned or used with the given arguments."""


class NoContactError(ContactModelError):
    """The link's receptive field holds (almost) no surface features: the link does
    not touch the object in this demonstration, so it has no contact model."""


@dataclass(frozen=True)
class ReceptiveField:
    """Features in the field of one link pose: their indices (K,), distances to
    the link surface (K,) and field values F (K,)."""

    index: NDArray[np.intp]
    distance: FloatArray
    value: FloatArray


@dataclass(frozen=True)
class ContactModel:
    """Contact model M_i^g of one link: `density` over (u, r), u = v^-1 o s_i."""

    link: int
    name: str
    density: ObjectDensity
    mass: float  # sum_j w_j F_i(v_j)
    support: float  # sum_j F_i(v_j), effective number of features

    def __len__(self) -> int:
        return len(self.density)


@dataclass(frozen=True)
class GraspContactModels:
    """Contact models of one demonstrated grasp: models of the touching links, the
    contact mass and support of every link (L,), and the names of links without a
    model."""

    models: tuple[ContactModel, ...]
    masses: FloatArray
    supports: FloatArray
    missing: tuple[str, ...] = field(default=())


def _check_features(features: SurfaceFeatures) -> None:
    if len(features) == 0:
        raise EmptyCloudError("the demonstration cloud has no surface features")


def _check_poses(link_poses: ArrayLike, n_links: int) -> FloatArray:
    t = np.asarray(link_poses, dtype=np.float64)
    if t.shape[-3:] != (n_links, 4, 4) or not np.isfinite(t).all():
        raise ContactModelError(
            f"link poses must be finite (..., {n_links}, 4, 4), got shape {t.shape}"
        )
    return t


def _field_pairs(
    features: SurfaceFeatures,
    link_poses: FloatArray,
    hand: HandModel,
    delta: float,
    tree: cKDTree | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """(pose row, feature index, distance) for all pairs within delta; link poses
    flattened to (B*L, 4, 4)."""
    flat = link_poses.reshape(-1, 4, 4)
    nl = hand.n_links
    li = np.tile(np.arange(nl), flat.shape[0] // nl)
    centre_w = np.einsum("bij,bj->bi", flat[:, :3, :3], hand.centres[li]) + flat[:, :3, 3]
    radius = np.linalg.norm(hand.half_extents[li], axis=1) + delta
    tree = tree if tree is not None else cKDTree(features.p)
    lists = tree.query_ball_point(centre_w, radius, workers=worker_threads())
    counts = np.fromiter(map(len, lists), dtype=np.intp, count=len(lists))
    j = np.fromiter(chain.from_iterable(lists), dtype=np.intp, count=int(counts.sum()))
    b = np.repeat(np.arange(flat.shape[0]), counts)
    rel = features.p[j] - flat[b, :3, 3]
    local = np.einsum("kji,kj->ki", flat[b, :3, :3], rel)
    d = np.maximum(box_signed_distance(local, hand.centres[li[b]], hand.half_extents[li[b]]), 0.0)
    keep = d < delta
    return b[keep], j[keep], d[keep]


def _object_weights(features: SurfaceFeatures, weights: ArrayLike | None) -> FloatArray:
    n = len(features)
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ContactModelError(f"weights must be {n} finite non-negative numbers, sum > 0")
    return np.asarray(w / w.sum(), dtype=np.float64)


def contact_masses(
    features: SurfaceFeatures,
    link_poses: ArrayLike,
    hand: HandModel,
    *,
    weights: ArrayLike | None = None,
    delta: float = DEFAULT_DELTA,
    lam: float = DEFAULT_LAMBDA,
    tree: cKDTree | None = None,
) -> FloatArray:
    """Contact mass sum_j w_j F_i(v_j) per link: world link poses (..., L, 4, 4)
    -> (..., L). Batched over any number of hand poses (one KD-tree query)."""
    _check_features(features)
    t = _check_poses(link_poses, hand.n_links)
    w = _object_weights(features, weights)
    b, j, d = _field_pairs(features, t, hand, delta, tree)
    out = np.bincount(b, weights=w[j] * np.exp(-lam * d), minlength=int(np.prod(t.shape[:-2])))
    return np.asarray(out.reshape(t.shape[:-2]))


def receptive_field(
    features: SurfaceFeatures,
    link_poses: ArrayLike,
    hand: HandModel,
    link: int,
    *,
    delta: float = DEFAULT_DELTA,
    lam: float = DEFAULT_LAMBDA,
) -> ReceptiveField:
    """The features in the receptive field of `link` for one hand pose (L, 4, 4)."""
    _check_features(features)
    t = _check_poses(link_poses, hand.n_links)
    if t.ndim != 3:
        raise ContactModelError("receptive_field takes the link poses of one hand pose (L, 4, 4)")
    b, j, d = _field_pairs(features, t, hand, delta)
    sel = b == link
    return ReceptiveField(j[sel], d[sel], np.exp(-lam * d[sel]))


def relative_poses(
    feature_p: FloatArray, feature_q: FloatArray, link_pose: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """u = v^-1 o s for features v (p (K,3), q (K,4)) and link poses s (K or 1, 4, 4):
    positions (K,3) and quaternions (K,4) xyzw, w >= 0."""
    rv = Rotation.from_quat(feature_q).as_matrix()
    s = np.broadcast_to(link_pose, (feature_p.shape[0], 4, 4))
    p = np.einsum("kji,kj->ki", rv, s[:, :3, 3] - feature_p)
    q = np.asarray(Rotation.from_matrix(np.einsum("kji,kjl->kil", rv, s[:, :3, :3])).as_quat())
    q = q.reshape(-1, 4)
    q[q[:, 3] < 0] *= -1.0
    return np.asarray(p), np.asarray(q)


def learn_contact_models(
    features: SurfaceFeatures,
    link_poses: ArrayLike,
    hand: HandModel,
    *,
    weights: ArrayLike | None = None,
    delta: float = DEFAULT_DELTA,
    lam: float = DEFAULT_LAMBDA,
    min_support: float = DEFAULT_MIN_SUPPORT,
    sigma_p: float = DEFAULT_SIGMA_P,
    kappa: float = DEFAULT_KAPPA,
    sigma_r: float = DEFAULT_SIGMA_R,
) -> GraspContactModels:
    """Contact models (eq. 4) of every link of one demonstrated grasp: features of
    the demonstration cloud, world link poses (L, 4, 4). Links whose support is
    below `min_support` are listed in `missing`; if no link touches the object,
    NoContactError."""
    _check_features(features)
    t = _check_poses(link_poses, hand.n_links)
    if t.ndim != 3:
        raise ContactModelError("learn_contact_models takes one hand pose (L, 4, 4)")
    w = _object_weights(features, weights)
    b, j, d = _field_pairs(features, t, hand, delta)
    f = np.exp(-lam * d)
    nl = hand.n_links
    supports = np.bincount(b, weights=f, minlength=nl)
    masses = np.bincount(b, weights=w[j] * f, minlength=nl)
    models, missing = [], []
    for i in range(nl):  # per link (16), not per point
        if supports[i] < min_support:
            missing.append(hand.names[i])
            continue
        sel = b == i
        ji = j[sel]
        up, uq = relative_poses(features.p[ji], features.q[ji], t[i])
        dens = ObjectDensity(
            up, uq, features.r[ji], w[ji] * f[sel], sigma_p=sigma_p, kappa=kappa, sigma_r=sigma_r
        )
        models.append(ContactModel(i, hand.names[i], dens, float(masses[i]), float(supports[i])))
    if not models:
        raise NoContactError(
            f"no link of the hand has {min_support:g} effective surface features within "
            f"{delta * 1e3:g} mm (largest support {supports.max():.3g}): the hand does not "
            "touch the object; check the wrist pose and the cloud's frame"
        )
    return GraspContactModels(
        tuple(models), np.asarray(masses, float), np.asarray(supports, float), tuple(missing)
    )


def learn_contact_model(
    features: SurfaceFeatures,
    link_poses: ArrayLike,
    hand: HandModel,
    link: int,
    **kwargs: float,
) -> ContactModel:
    """The contact model of one link, or NoContactError if it has none."""
    if not 0 <= link < hand.n_links:
        raise ContactModelError(f"link index {link} outside 0..{hand.n_links - 1}")
    try:
        g = learn_contact_models(features, link_poses, hand, **kwargs)
    except NoContactError:
        g = None
    for m in g.models if g is not None else ():
        if m.link == link:
            return m
    raise NoContactError(
        f"link {hand.names[link]} has no surface features within its receptive field: "
        "it does not touch the object in this demonstration"
    )
