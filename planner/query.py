"""Query densities (paper eq. 5): where a link may be on a new object.

    Q_i(s) ~ sum_k w_k N3(p | p_k, sigma_p) Theta(q | q_k, kappa),

kernel centres s_k = v_k o u_k drawn by Monte Carlo: a feature (v_k, r_k) of the
new object's density V and a relative pose u_k ~ M_i(u | r_k) of the contact
model, with weight w_k = M_i(r_k). Here the features are drawn directly in
proportion to w_j V-weight_j * M_i(r_j) (importance resampling: the same density,
equal kernel weights, no kernels wasted on unmatched curvature); then a contact
kernel in proportion to its weight times N2(r_j | r_kernel, sigma_r); then its
relative pose plus kernel noise (Gaussian position, vMF orientation).

Everything batched: one (N, K) curvature matrix per model (in chunks), inverse-CDF
kernel draws on the rows of the drawn features, one pose composition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from rpgrip.planner.contact_model import ContactModel, ContactModelError
from rpgrip.planner.density import ObjectDensity, sample_vmf4
from rpgrip.planner.errors import EmptyCloudError
from rpgrip.planner.features import SurfaceFeatures

FloatArray = NDArray[np.float64]

DEFAULT_QUERY_KERNELS = 10_000  # FACTS.md: 5k-15k
_CHUNK = 2_000_000  # (feature, kernel) pairs per batch


class QueryError(ContactModelError):
    """A query density cannot be built: no feature of the new object matches the
    contact model's curvatures, or bad arguments."""


def poses_to_pq(poses: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(M,4,4) poses -> positions (M,3), quaternions (M,4) xyzw, w >= 0."""
    t = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    q = np.asarray(Rotation.from_matrix(t[:, :3, :3]).as_quat()).reshape(-1, 4)
    q[q[:, 3] < 0] *= -1.0
    return t[:, :3, 3].copy(), q


def rotation_quaternions(r: ArrayLike) -> FloatArray:
    """Unit quaternions (M,4) xyzw, w >= 0, of rotation matrices (M,3,3) (Shepperd:
    from the largest of 4 q_a^2, stable). Why: scipy's `Rotation.from_matrix` was
    a tenth of a planning query (per-call checks); this is the same numbers."""
    m = np.asarray(r, dtype=np.float64).reshape(-1, 3, 3)
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    # 4 q_a q_b for a, b in (x, y, z, w).
    o = np.empty((m.shape[0], 4, 4))
    o[:, 0, 0] = 1.0 + m00 - m11 - m22
    o[:, 1, 1] = 1.0 - m00 + m11 - m22
    o[:, 2, 2] = 1.0 - m00 - m11 + m22
    o[:, 3, 3] = 1.0 + m00 + m11 + m22
    o[:, 0, 1] = o[:, 1, 0] = m01 + m10
    o[:, 0, 2] = o[:, 2, 0] = m02 + m20
    o[:, 1, 2] = o[:, 2, 1] = m12 + m21
    o[:, 0, 3] = o[:, 3, 0] = m21 - m12
    o[:, 1, 3] = o[:, 3, 1] = m02 - m20
    o[:, 2, 3] = o[:, 3, 2] = m10 - m01
    k = np.argmax(np.diagonal(o, axis1=1, axis2=2), axis=1)
    q = o[np.arange(m.shape[0]), k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return np.asarray(q, dtype=np.float64)


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton products a b of unit quaternions (M,4) xyzw (the rotation a then b
    in a's frame, as scipy's `Rotation.__mul__`, without its per-call overhead)."""
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=1,
    )


def quat_rotate(q: FloatArray, v: FloatArray) -> FloatArray:
    """Vectors v (M,3) rotated by unit quaternions q (M,4) xyzw."""
    u, w = q[:, :3], q[:, 3:]
    t = 2.0 * np.cross(u, v)
    return np.asarray(v + w * t + np.cross(u, t))


def pq_to_poses(p: ArrayLike, q: ArrayLike) -> FloatArray:
    pa = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((pa.shape[0], 4, 4))
    out[:, :3, :3] = Rotation.from_quat(np.asarray(q).reshape(-1, 4)).as_matrix()
    out[:, :3, 3] = pa
    out[:, 3, 3] = 1.0
    return out


def kernel_log(
    p: FloatArray, mu: FloatArray, dots: FloatArray, sigma_p: float, kappa: float
) -> FloatArray:
    """Unnormalised log of the pose kernel N3 * Theta (up to constants)."""
    sq = ((p - mu) ** 2).sum(axis=-1)
    return np.asarray(-0.5 * sq / sigma_p**2 + kappa * (np.abs(dots) - 1.0))


def _log_curvature_match(
    model: ContactModel, r: FloatArray, dtype: type[np.floating[Any]] = np.float64
) -> NDArray[np.floating[Any]]:
    """log(w_k N2(r_j | r_k)) for all features j (N,) and kernels k (K,) -> (N, K).

    Expanded, |r_j - r_k|^2 = |r_j|^2 + |r_k|^2 - 2 r_j.r_k: the cross term as two
    broadcast products (r_j1 a_k1 + r_j2 a_k2, a_k = r_k / sigma_r^2), not an
    (N,2)x(2,K) matmul (BLAS with an inner dimension of 2: 3x slower), and no
    (N,K,2) difference array. `dtype` float32 (what the query sampling uses)
    halves the memory traffic of the (N, K) matrices, 2.5x faster; its error is
    below 1e-4 nats for curvatures up to ~1e3 1/m, nothing next to the Monte Carlo
    noise of the draws it steers."""
    d = model.density
    inv = 1.0 / d.sigma_r**2
    with np.errstate(divide="ignore"):
        col = np.log(d.weights) - 0.5 * inv * np.einsum("ij,ij->i", d.r, d.r)
    col -= np.log(2.0 * np.pi * d.sigma_r**2)
    row = -0.5 * inv * np.einsum("ij,ij->i", r, r)
    a = (d.r * inv).astype(dtype)  # (K, 2)
    rr = r.astype(dtype)
    out = np.multiply(rr[:, :1], a[None, :, 0])
    out += rr[:, 1:2] * a[None, :, 1]
    out += row.astype(dtype)[:, None]
    out += col.astype(dtype)[None, :]
    return out


def _logsumexp_rows_inplace(a: NDArray[np.floating[Any]]) -> FloatArray:
    """log sum_k exp(a[:, k]) -> (N,) float64; overwrites a (no temporaries)."""
    mx = a.max(axis=1, keepdims=True)
    np.subtract(a, mx, out=a)
    np.exp(a, out=a)
    total = np.log(a.sum(axis=1, dtype=np.float64))
    return np.asarray(np.asarray(mx[:, 0], dtype=np.float64) + total, dtype=np.float64)


def _row_searchsorted(
    cum: FloatArray, rows: NDArray[np.intp], target: FloatArray
) -> NDArray[np.intp]:
    """Per i, the number of entries of the non-decreasing row cum[rows[i]] that are
    <= target[i] (`np.searchsorted(cum[rows[i]], target[i], side="right")`),
    vectorised: a binary search over all i at once, ceil(log2(K + 1)) steps."""
    n, width = rows.shape[0], cum.shape[1]
    lo = np.zeros(n, dtype=np.intp)
    hi = np.full(n, width, dtype=np.intp)
    flat = cum.reshape(-1)
    base = rows * width
    for _ in range(int(width).bit_length()):
        mid = (lo + hi) >> 1
        go = flat[base + np.minimum(mid, width - 1)] <= target
        go &= mid < hi
        lo = np.where(go, mid + 1, lo)
        hi = np.where(go, hi, mid)
    return lo


def _sample_rows(
    logits: NDArray[np.floating[Any]], rows: NDArray[np.intp], rng: np.random.Generator
) -> NDArray[np.intp]:
    """One column k per draw i, with probability exp(logits[rows[i], k]) / sum_k
    (a categorical draw per row of `logits` (U, K), -inf for "never"; every row
    needs a finite entry), by inverse CDF: per row the cumulative sums of
    exp(logits - row max) (float64, exact per row), per draw a uniform times the
    row total, found by a per-row binary search. The same distribution as the
    Gumbel-max argmax over an (n, K) matrix of fresh Gumbels, with one uniform per
    draw instead of K, and the row computed once for all draws of it."""
    cum = np.exp(logits - logits.max(axis=1, keepdims=True))
    np.cumsum(cum, axis=1, out=cum)
    total = cum[:, -1]
    # u * total may round up to total (u < 1): keep it below, so that a trailing
    # kernel of weight 0 is never drawn.
    top = np.nextafter(total, 0.0)[rows]
    target = np.minimum(rng.random(rows.shape[0]) * total[rows], top)
    return _row_searchsorted(cum, rows, target)


@dataclass(frozen=True)
class QueryDensity:
    """Q_i over world link poses; `density` holds the kernel centres (r unused)."""

    link: int
    name: str
    density: ObjectDensity
    log_match: float  # log of the mean curvature match M_i(r) over the new object

    def __len__(self) -> int:
        return len(self.density)

    @property
    def centres(self) -> FloatArray:
        """Kernel centres as poses (K_Q, 4, 4)."""
        return pq_to_poses(self.density.p, self.density.q)

    def log_likelihood_pq(self, p: ArrayLike, q: ArrayLike) -> FloatArray:
        """log Q_i at poses given as positions (M,3) and quaternions (M,4) -> (M,);
        -inf farther than 4 sigma_p from every kernel."""
        p_ = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        zeros = np.zeros((p_.shape[0], 2))
        # The curvature factor N2(0 | 0, sigma_r) is a constant: take it out.
        const = -np.log(2.0 * np.pi * self.density.sigma_r**2)
        return np.asarray(self.density.log_density(p_, q, zeros) - const)

    def log_likelihood(self, poses: ArrayLike) -> FloatArray:
        """log Q_i at world link poses (M, 4, 4) -> (M,)."""
        p, q = poses_to_pq(poses)
        return self.log_likelihood_pq(p, q)

    def best_pose(self, candidates: int = 1000, refine: int = 5) -> tuple[FloatArray, float]:
        """The best of the first `candidates` kernel centres (they are i.i.d. draws),
        by likelihood, then `refine` mean-shift steps: an estimate of the mode,
        (4, 4) pose and its log Q_i."""
        m = max(1, min(int(candidates), len(self)))
        ll = self.log_likelihood_pq(self.density.p[:m], self.density.q[:m])
        k = int(np.argmax(ll))
        p, q = self.density.p[k], self.density.q[k]
        d = self.density
        for _ in range(refine):  # mean-shift steps over all kernels (sign-aligned quaternions)
            dots = d.q @ q
            lw = d._log_w + kernel_log(d.p, p, dots, d.sigma_p, d.kappa)
            w = np.exp(lw - lw.max())
            p = (w[:, None] * d.p).sum(axis=0) / w.sum()
            qm = (w[:, None] * d.q * np.sign(dots)[:, None]).sum(axis=0)
            q = qm / np.linalg.norm(qm)
        best = float(self.log_likelihood_pq(p, q)[0])
        if best < ll[k]:
            p, q, best = self.density.p[k], self.density.q[k], float(ll[k])
        return pq_to_poses(p, q)[0], best


def query_density(
    model: ContactModel,
    features: SurfaceFeatures,
    rng: np.random.Generator,
    *,
    n: int = DEFAULT_QUERY_KERNELS,
    weights: ArrayLike | None = None,
    noise: bool = True,
) -> QueryDensity:
    """The query density of `model` on a new object's features (eq. 5), n kernels."""
    if len(features) == 0:
        raise EmptyCloudError("the test cloud has no surface features")
    if n < 1:
        raise QueryError(f"a query density needs at least one kernel, got n={n}")
    nf = len(features)
    if weights is None:
        w_obj = np.full(nf, 1.0 / nf)
    else:
        w_obj = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w_obj.shape != (nf,) or not np.isfinite(w_obj).all() or (w_obj < 0).any():
            raise QueryError(f"weights must be {nf} finite non-negative numbers")
        w_obj = w_obj / max(w_obj.sum(), 1e-300)
    dm = model.density
    nk = len(dm)
    step = max(1, _CHUNK // nk)
    log_m = np.empty(nf)
    for s in range(0, nf, step):
        lm = _log_curvature_match(model, features.r[s : s + step], np.float32)
        log_m[s : s + step] = _logsumexp_rows_inplace(lm)
    with np.errstate(divide="ignore"):
        logit = np.log(w_obj) + log_m
    top = logit.max()
    if not np.isfinite(top):
        raise QueryError(
            f"no feature of the new object matches the curvatures of the contact model of "
            f"{model.name}"
        )
    prob = np.exp(logit - top)
    log_match = float(top + np.log(prob.sum()))
    j = rng.choice(nf, size=n, p=prob / prob.sum())
    # A contact kernel per draw, conditional on the drawn feature's curvature: the
    # curvature match once per distinct drawn feature, then inverse-CDF draws.
    uj, row = np.unique(j, return_inverse=True)
    k = _sample_rows(_log_curvature_match(model, features.r[uj]), row.reshape(-1), rng)
    up = dm.p[k]
    uq = dm.q[k]
    if noise:
        up = up + rng.normal(scale=dm.sigma_p, size=up.shape)
        uq = sample_vmf4(uq, dm.kappa, rng)
    v = features.q[j]
    p = features.p[j] + quat_rotate(v, up)
    q = quat_multiply(v, uq)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    dens = ObjectDensity(
        p, q, np.zeros((n, 2)), sigma_p=dm.sigma_p, kappa=dm.kappa, sigma_r=dm.sigma_r
    )
    return QueryDensity(model.link, model.name, dens, log_match)
