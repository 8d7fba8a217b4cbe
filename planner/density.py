"""Object density (paper eq. 2) with the factorised kernel (eq. 3).

    V(x) = sum_j w_j K(x | x_j, sigma),
    K(x | mu, sigma) = N3(p | mu_p, sigma_p) * Theta(q | mu_q, kappa) * N2(r | mu_r, sigma_r)

N_n is an isotropic n-variate Gaussian; Theta is the equal mixture of the two
antipodal von Mises-Fisher densities on S^3 at mu_q and -mu_q, so that q and -q
are the same orientation:

    Theta(q | mu, kappa) = C4(kappa) * cosh(kappa * q.mu),  C4 = kappa / (4 pi^2 I_1(kappa)),

normalised over S^3 (area 2 pi^2). Quaternions are unit (x, y, z, w) as in
`rpgrip.planner.features`. Everything is in log space and batched: kernels are
found per query with a cKDTree on positions within `cutoff` * sigma_p, and summed
with a segmented logsumexp.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.special import ive

from rpgrip.host.threads import worker_threads
from rpgrip.planner.errors import DensityError
from rpgrip.planner.features import SurfaceFeatures

FloatArray = NDArray[np.float64]

# FACTS.md (Golem defaults): position kernel 5 mm, orientation concentration ~200.
DEFAULT_SIGMA_P = 0.005
DEFAULT_KAPPA = 200.0
# Curvature bandwidth (1/m): not in FACTS.md; a choice of this implementation.
DEFAULT_SIGMA_R = 10.0
DEFAULT_CUTOFF = 4.0  # kernels farther than cutoff * sigma_p from a query are ignored
_PAIR_CHUNK = 4_000_000  # (query, kernel) pairs per batch in the dense evaluation


# --- log kernels (broadcasting over leading axes) -------------------------------------


def log_gaussian(x: ArrayLike, mu: ArrayLike, sigma: float) -> FloatArray:
    """log N_n(x | mu, sigma^2 I), n the last axis length."""
    d = np.asarray(x, dtype=np.float64) - np.asarray(mu, dtype=np.float64)
    n = d.shape[-1]
    sq = np.einsum("...i,...i->...", d, d)
    return np.asarray(-0.5 * sq / sigma**2 - 0.5 * n * np.log(2.0 * np.pi * sigma**2))


def vmf4_log_normaliser(kappa: float) -> float:
    """log C4(kappa) = log(kappa / (4 pi^2 I_1(kappa))), stable for large kappa
    (I_1(kappa) = ive(1, kappa) * exp(kappa))."""
    if not (kappa > 0 and np.isfinite(kappa)):
        raise DensityError(f"the vMF concentration must be positive and finite, got {kappa}")
    return float(np.log(kappa) - np.log(4.0 * np.pi**2) - np.log(ive(1, kappa)) - kappa)


def log_vmf_antipodal(q: ArrayLike, mu: ArrayLike, kappa: float) -> FloatArray:
    """log Theta(q | mu, kappa) = log(C4 * cosh(kappa q.mu)) over unit quaternions."""
    t = np.abs(
        np.einsum("...i,...i->...", np.asarray(q, dtype=np.float64), np.asarray(mu, np.float64))
    )
    return _log_theta_from_dot(t, kappa, vmf4_log_normaliser(kappa))


def _log_theta_from_dot(abs_dot: FloatArray, kappa: float, log_c: float) -> FloatArray:
    # log cosh(x) = |x| + log1p(exp(-2|x|)) - log 2
    return np.asarray(
        log_c + kappa * abs_dot + np.log1p(np.exp(-2.0 * kappa * abs_dot)) - np.log(2.0)
    )


def sample_vmf4(mu: ArrayLike, kappa: float, rng: np.random.Generator) -> FloatArray:
    """One sample per row of mu (M,4) from the vMF on S^3 (Wood 1994), mean mu."""
    mu = np.asarray(mu, dtype=np.float64).reshape(-1, 4)
    vmf4_log_normaliser(kappa)  # validates kappa
    m = mu.shape[0]
    dim1 = 3.0  # dimension - 1
    b = dim1 / (2.0 * kappa + np.sqrt(4.0 * kappa**2 + dim1**2))  # stable form
    x0 = (1.0 - b) / (1.0 + b)
    c = kappa * x0 + dim1 * np.log(1.0 - x0**2)
    w = np.empty(m)
    todo = np.arange(m)
    while todo.size:
        z = rng.beta(dim1 / 2.0, dim1 / 2.0, size=todo.size)
        cand = (1.0 - (1.0 + b) * z) / (1.0 - (1.0 - b) * z)
        u = rng.uniform(size=todo.size)
        ok = kappa * cand + dim1 * np.log(1.0 - x0 * cand) - c >= np.log(u)
        w[todo[ok]] = cand[ok]
        todo = todo[~ok]
    g = rng.normal(size=(m, 4))
    g -= np.einsum("ij,ij->i", g, mu)[:, None] * mu
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    out = w[:, None] * mu + np.sqrt(np.clip(1.0 - w**2, 0.0, None))[:, None] * g
    return np.asarray(out / np.linalg.norm(out, axis=1, keepdims=True))


# --- the density -------------------------------------------------------------------------


@dataclass(frozen=True)
class DensitySamples:
    """Samples of a density: p (M,3), q (M,4) xyzw with w >= 0, r (M,2), and the
    index (M,) of the kernel each was drawn from."""

    p: FloatArray
    q: FloatArray
    r: FloatArray
    index: NDArray[np.intp]


def _as_rows(a: ArrayLike, width: int, name: str) -> FloatArray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DensityError(f"{name} is not numeric: {e}") from e
    if x.ndim == 1 and x.shape[0] == width:
        x = x[None, :]
    if x.ndim != 2 or x.shape[1] != width:
        raise DensityError(f"{name} must have shape (N, {width}), got {x.shape}")
    if not np.isfinite(x).all():
        raise DensityError(f"{name} holds NaN or infinite values")
    return x


class ObjectDensity:
    """Kernel density over features x = (p, q, r) (eq. 2, 3), weights summing to 1."""

    def __init__(
        self,
        p: ArrayLike,
        q: ArrayLike,
        r: ArrayLike,
        weights: ArrayLike | None = None,
        *,
        sigma_p: float = DEFAULT_SIGMA_P,
        kappa: float = DEFAULT_KAPPA,
        sigma_r: float = DEFAULT_SIGMA_R,
    ) -> None:
        self.p = _as_rows(p, 3, "kernel positions p")
        n = self.p.shape[0]
        if n == 0:
            raise DensityError("a density needs at least one kernel")
        q_ = _as_rows(q, 4, "kernel quaternions q")
        self.r = _as_rows(r, 2, "kernel curvatures r")
        if q_.shape[0] != n or self.r.shape[0] != n:
            raise DensityError(
                f"p, q, r must have the same length, got {n}, {q_.shape[0]}, {self.r.shape[0]}"
            )
        qn = np.linalg.norm(q_, axis=1)
        if (qn < 1e-9).any():
            raise DensityError("kernel quaternions must be non-zero")
        self.q = q_ / qn[:, None]
        if weights is None:
            w = np.full(n, 1.0 / n)
        else:
            w = np.asarray(weights, dtype=np.float64).reshape(-1)
            if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                raise DensityError(f"weights must be {n} finite non-negative numbers, sum > 0")
            w = w / w.sum()
        self.weights = w
        for name, v in (("sigma_p", sigma_p), ("sigma_r", sigma_r)):
            if not (v > 0 and np.isfinite(v)):
                raise DensityError(f"{name} must be positive and finite, got {v}")
        self.sigma_p = float(sigma_p)
        self.sigma_r = float(sigma_r)
        self.kappa = float(kappa)
        self._log_c4 = vmf4_log_normaliser(self.kappa)
        with np.errstate(divide="ignore"):
            self._log_w = np.log(w)
        self._position_tree: cKDTree | None = None  # built on first use (`_tree`)
        self._pose_tree: PoseDensityStack | None = None

    @classmethod
    def from_features(
        cls,
        features: SurfaceFeatures,
        weights: ArrayLike | None = None,
        *,
        sigma_p: float = DEFAULT_SIGMA_P,
        kappa: float = DEFAULT_KAPPA,
        sigma_r: float = DEFAULT_SIGMA_R,
    ) -> ObjectDensity:
        """The object density V^g of a cloud's features (uniform weights by default)."""
        return cls(
            features.p,
            features.q,
            features.r,
            weights,
            sigma_p=sigma_p,
            kappa=kappa,
            sigma_r=sigma_r,
        )

    @classmethod
    def restore(
        cls,
        p: ArrayLike,
        q: ArrayLike,
        r: ArrayLike,
        weights: ArrayLike,
        *,
        sigma_p: float,
        kappa: float,
        sigma_r: float,
    ) -> ObjectDensity:
        """A density with exactly these (saved) kernel arrays: validated as by the
        constructor, but q and the weights are kept bit for bit instead of being
        normalised again (a saved model must give the same log-likelihoods)."""
        d = cls(p, q, r, weights, sigma_p=sigma_p, kappa=kappa, sigma_r=sigma_r)
        q_ = np.array(q, dtype=np.float64).reshape(d.q.shape)
        w = np.array(weights, dtype=np.float64).reshape(d.weights.shape)
        if not (np.allclose(q_, d.q, atol=1e-9) and np.allclose(w, d.weights, rtol=1e-9)):
            raise DensityError("saved kernel quaternions or weights are not normalised")
        d.q, d.weights = q_, w
        with np.errstate(divide="ignore"):
            d._log_w = np.log(w)
        return d

    def __len__(self) -> int:
        return int(self.p.shape[0])

    @property
    def _tree(self) -> cKDTree:
        """KD-tree of the kernel positions, built when first needed: the optimiser's
        query densities never use it (50 builds a query saved)."""
        if self._position_tree is None:
            self._position_tree = cKDTree(self.p)
        return self._position_tree

    def log_kernels(self, p: ArrayLike, q: ArrayLike, r: ArrayLike, index: ArrayLike) -> FloatArray:
        """log(w_j K(x_i | x_j)) for pairs: query rows i of p, q, r (M,...) with kernel
        indices j = index (M,). Broadcasts; no truncation."""
        j = np.asarray(index, dtype=np.intp)
        p_ = np.asarray(p, dtype=np.float64)
        q_ = np.asarray(q, dtype=np.float64)
        r_ = np.asarray(r, dtype=np.float64)
        t = np.abs(np.einsum("...i,...i->...", q_, self.q[j]))
        return np.asarray(
            self._log_w[j]
            + log_gaussian(p_, self.p[j], self.sigma_p)
            + _log_theta_from_dot(t, self.kappa, self._log_c4)
            + log_gaussian(r_, self.r[j], self.sigma_r)
        )

    def log_density(
        self,
        p: ArrayLike,
        q: ArrayLike,
        r: ArrayLike,
        *,
        cutoff: float | None = DEFAULT_CUTOFF,
    ) -> FloatArray:
        """log V(x) at M query features (p (M,3), q (M,4), r (M,2)) -> (M,).

        Only kernels within cutoff * sigma_p of a query count (relative error below
        exp(-cutoff^2 / 2) per kernel); a query with none gets -inf. cutoff=None sums
        over all kernels (dense, in chunks)."""
        pq = _as_rows(p, 3, "query positions p")
        qq = _as_rows(q, 4, "query quaternions q")
        rq = _as_rows(r, 2, "query curvatures r")
        m = pq.shape[0]
        if qq.shape[0] != m or rq.shape[0] != m:
            raise DensityError("query p, q, r must have the same length")
        qq = qq / np.maximum(np.linalg.norm(qq, axis=1, keepdims=True), 1e-12)
        out = np.full(m, -np.inf)
        if m == 0:
            return out
        if cutoff is None:
            step = max(1, _PAIR_CHUNK // len(self))
            ks = np.arange(len(self))
            for s in range(0, m, step):
                sl = slice(s, s + step)
                lk = self.log_kernels(
                    pq[sl, None, :], qq[sl, None, :], rq[sl, None, :], ks[None, :]
                )
                out[sl] = _logsumexp_rows(lk)
            return out
        if not cutoff > 0:
            raise DensityError(f"cutoff must be positive or None, got {cutoff}")
        lists = self._tree.query_ball_point(pq, cutoff * self.sigma_p, workers=worker_threads())
        counts = np.fromiter(map(len, lists), dtype=np.intp, count=m)
        if counts.sum() == 0:
            return out
        j = np.fromiter(chain.from_iterable(lists), dtype=np.intp, count=int(counts.sum()))
        i = np.repeat(np.arange(m), counts)
        lk = self.log_kernels(pq[i], qq[i], rq[i], j)
        has = counts > 0
        out[has] = _logsumexp_segments(lk, counts)
        return out

    def log_pose_density(
        self, p: FloatArray, q: FloatArray, *, cutoff: float = DEFAULT_CUTOFF
    ) -> FloatArray:
        """log sum_j w_j N3(p | p_j) Theta(q | q_j) (no curvature factor) at M poses
        (p (M,3), q (M,4) unit) -> (M,), -inf where no kernel counts.

        Only kernels within `cutoff` in the joint metric |dp|^2 / sigma_p^2 +
        kappa |q -+ q_j|^2 count: that is the kernel's exponent, -0.5 * metric
        (kappa |q - q_j|^2 = 2 kappa (1 - q.q_j)), so each dropped kernel is below
        exp(-cutoff^2 / 2) of its peak, as in `log_density`, but the cut is on
        position and orientation together: far fewer pairs than a position ball.
        See `PoseDensityStack` (a stack of this one density)."""
        if self._pose_tree is None:
            self._pose_tree = PoseDensityStack([self])
        p_ = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        return self._pose_tree.log_density(
            p_, q, np.zeros(p_.shape[0], dtype=np.intp), cutoff=cutoff
        )

    def log_density_features(
        self, features: SurfaceFeatures, *, cutoff: float | None = DEFAULT_CUTOFF
    ) -> FloatArray:
        return self.log_density(features.p, features.q, features.r, cutoff=cutoff)

    def sample(self, n: int, rng: np.random.Generator) -> DensitySamples:
        """n samples: a kernel by weight, then position, orientation (Wood's vMF
        sampler, sign canonicalised to w >= 0: q and -q are equal) and curvature."""
        if n < 0:
            raise DensityError(f"the number of samples must be >= 0, got {n}")
        j = rng.choice(len(self), size=n, p=self.weights)
        p = self.p[j] + rng.normal(scale=self.sigma_p, size=(n, 3))
        q = sample_vmf4(self.q[j], self.kappa, rng) if n else np.zeros((0, 4))
        q[q[:, 3] < 0] *= -1.0
        r = self.r[j] + rng.normal(scale=self.sigma_r, size=(n, 2))
        return DensitySamples(p=p, q=q, r=r, index=np.asarray(j, dtype=np.intp))


DEFAULT_NEAREST = 64  # kernels per query in the k-nearest pass of `PoseDensityStack`
_SECOND_PASS = 8  # the poses it does not settle: a pass with 8x as many, then the ball
_CELL_SPLIT = 3  # position cells of the stack's pose filter: cutoff / 3 wide


class PoseDensityStack:
    """The pose densities (`ObjectDensity.log_pose_density`) of several densities,
    evaluated together: pose i on density which[i]. Per density one 7-D KD-tree
    over (p / sigma_p, sqrt(kappa) q), each kernel twice (q and -q: the same
    orientation), built with sliding-midpoint splits (`balanced_tree=False`:
    1.5x faster queries here). Exact: the k nearest kernels (arrays, no Python
    lists) give the kernel exponents directly (-0.5 * distance^2, the joint
    metric); a pose whose k-th nearest kernel is still inside the cutoff is redone
    with 8k nearest, and if the 8k-th is still inside, with a ball query (every
    kernel within the cutoff), as before (the k-nearest passes: arrays, a tenth of
    the ball's time per pose; k = 64 then 512 instead of 32 then the ball: the
    contact term 1.4x faster). Poses in a position cell with no kernel near are
    -inf without a tree query."""

    def __init__(self, densities: Sequence[ObjectDensity], *, nearest: int = DEFAULT_NEAREST):
        if not densities:
            raise DensityError("a density stack needs at least one density")
        if nearest < 1:
            raise DensityError(f"nearest must be >= 1, got {nearest}")
        self.nearest = int(nearest)
        self.densities = list(densities)
        self.sizes = np.array([len(d) for d in densities], dtype=np.intp)
        self.ids = np.repeat(np.arange(len(densities)), self.sizes)
        self.inv_sigma = np.array([1.0 / d.sigma_p for d in densities])
        self.sqrt_kappa = np.sqrt(np.array([d.kappa for d in densities]))
        self.kappa = np.array([d.kappa for d in densities])
        self._trees: list[cKDTree] = []
        self._peaks: list[FloatArray] = []
        for d in densities:
            a = np.hstack([d.p / d.sigma_p, np.sqrt(d.kappa) * d.q])
            self._trees.append(
                cKDTree(np.vstack([a, a * [1, 1, 1, -1, -1, -1, -1]]), balanced_tree=False)
            )
            # log w_j N3 Theta at the kernel's own peak: log Theta(t=1) = log_c4 +
            # kappa - log 2 (+ log1p(exp(-2 kappa)), below 1e-17 for the kappa the
            # fast pass accepts); a last -inf entry for "no kernel".
            peak = d._log_w + d._log_c4 + d.kappa - np.log(2.0)
            peak -= 1.5 * np.log(2.0 * np.pi * d.sigma_p**2)
            self._peaks.append(np.concatenate([peak, peak, [-np.inf]]))
        self._cells: dict[float, tuple[FloatArray, float, NDArray[np.bool_]]] = {}

    def _occupied(self, cutoff: float) -> tuple[FloatArray, float, NDArray[np.bool_]]:
        """Per density, a grid of cells cutoff / 3 wide over the kernel positions (in
        sigma_p units), true where a kernel lies within 3 cells along every axis:
        a pose in a false cell has no kernel within `cutoff` in position (some axis
        is more than 3 cells, so more than cutoff, away), hence none in the joint
        metric, so it is -inf without a tree query. (Cells a third of the cutoff:
        a third of the poses that pass is farther than the cutoff and would come
        back -inf; with cells as wide as the cutoff, grown by one, that was half.)
        Returns (corner, cell width, grid)."""
        if cutoff not in self._cells:
            g = _CELL_SPLIT
            h = cutoff / g
            x = np.vstack([t.data[:n, :3] for t, n in zip(self._trees, self.sizes, strict=True)])
            lo = x.min(axis=0) - (g + 1.5) * h  # kernels from cell g + 1: an empty rim
            c = np.floor((x - lo) / h).astype(np.intp)
            shape = (len(self), *(c.max(axis=0) + g + 2))
            occ = np.zeros(shape, dtype=bool)
            occ[self.ids, c[:, 0], c[:, 1], c[:, 2]] = True
            for axis in (1, 2, 3):  # a cube of 2g + 1 cells: one axis at a time
                grown = occ.copy()
                n = shape[axis]
                for k in range(1, g + 1):
                    lo_sl = [slice(None)] * 4
                    hi_sl = [slice(None)] * 4
                    lo_sl[axis], hi_sl[axis] = slice(0, n - k), slice(k, n)
                    grown[tuple(lo_sl)] |= occ[tuple(hi_sl)]
                    grown[tuple(hi_sl)] |= occ[tuple(lo_sl)]
                occ = grown
            self._cells[cutoff] = (lo, h, occ)
        return self._cells[cutoff]

    def __len__(self) -> int:
        return len(self.densities)

    def log_density(
        self,
        p: ArrayLike,
        q: ArrayLike,
        which: ArrayLike,
        *,
        cutoff: float = DEFAULT_CUTOFF,
        nearest: int | None = None,
    ) -> FloatArray:
        """log pose density of density which[i] at pose (p[i] (3,), q[i] (4,) unit)
        -> (M,), -inf where no kernel is within `cutoff` (joint metric). With
        `nearest`, only that many nearest kernels count, in one pass: a lower
        bound, cheap where kernels crowd (a screen of seeds put on kernels)."""
        if not cutoff > 0:
            raise DensityError(f"cutoff must be positive, got {cutoff}")
        p_ = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        q_ = np.asarray(q, dtype=np.float64).reshape(-1, 4)
        w = np.asarray(which, dtype=np.intp).reshape(-1)
        m = p_.shape[0]
        out = np.full(m, -np.inf)
        if m == 0:
            return out
        if q_.shape[0] != m or w.shape[0] != m:
            raise DensityError("p, q and which must have the same length")
        if (w < 0).any() or (w >= len(self)).any():
            raise DensityError(f"density indices must be in [0, {len(self)})")
        x = np.empty((m, 7))
        x[:, :3] = p_ * self.inv_sigma[w, None]
        x[:, 3:7] = q_ * self.sqrt_kappa[w, None]
        lo, cell, occ = self._occupied(cutoff)
        c = np.floor((x[:, :3] - lo) / cell).astype(np.intp)
        np.clip(c, 0, np.asarray(occ.shape[1:]) - 1, out=c)  # the grid's rim is empty
        cand = np.flatnonzero(occ[w, c[:, 0], c[:, 1], c[:, 2]])
        cand = cand[np.argsort(w[cand], kind="stable")]
        bounds = np.searchsorted(w[cand], np.arange(len(self) + 1))
        for i in np.flatnonzero(np.diff(bounds)):
            rows = cand[bounds[i] : bounds[i + 1]]
            tree, n2 = self._trees[i], 2 * int(self.sizes[i])
            # The fast pass drops log1p(exp(-2 kappa t)), t >= 1 - cutoff^2 / (2 kappa).
            redo = rows
            if 2.0 * self.kappa[i] - cutoff**2 > 40.0:
                passes = (
                    (min(self.nearest, n2), min(_SECOND_PASS * self.nearest, n2))
                    if nearest is None
                    else (min(int(nearest), n2),)
                )
                for k in passes:
                    d, idx = tree.query(
                        x[redo], k=k, distance_upper_bound=cutoff, workers=worker_threads()
                    )
                    d = np.asarray(d).reshape(redo.size, k)
                    idx = np.minimum(np.asarray(idx).reshape(redo.size, k), n2)
                    out[redo] = _logsumexp_rows(self._peaks[i][idx] - 0.5 * np.square(d))
                    if nearest is not None:
                        redo = redo[:0]  # a lower bound: the k nearest only
                        break
                    redo = redo[np.isfinite(d[:, -1])] if k < n2 else redo[:0]
                    if not redo.size:
                        break
            if redo.size:
                out[redo] = self._ball(int(i), x[redo], p_[redo], q_[redo], cutoff)
        return out

    def _ball(
        self, i: int, x: FloatArray, p: FloatArray, q: FloatArray, cutoff: float
    ) -> FloatArray:
        """Every kernel of density i within the cutoff, each pair evaluated in full."""
        m = x.shape[0]
        out = np.full(m, -np.inf)
        lists = self._trees[i].query_ball_point(x, cutoff, workers=worker_threads())
        counts = np.fromiter(map(len, lists), dtype=np.intp, count=m)
        total = int(counts.sum())
        if total == 0:
            return out
        dens = self.densities[i]
        j = np.fromiter(chain.from_iterable(lists), dtype=np.intp, count=total) % len(dens)
        r = np.repeat(np.arange(m), counts)
        dp = p[r] - dens.p[j]
        t = np.abs(np.einsum("ij,ij->i", q[r], dens.q[j]))
        lk = (
            dens._log_w[j]
            - 0.5 * np.einsum("ij,ij->i", dp, dp) / dens.sigma_p**2
            + _log_theta_from_dot(t, dens.kappa, dens._log_c4)
        )
        has = counts > 0
        out[has] = _logsumexp_segments(lk, counts) - 1.5 * np.log(2.0 * np.pi * dens.sigma_p**2)
        return out


def _logsumexp_segments(values: FloatArray, counts: NDArray[np.intp]) -> FloatArray:
    """log sum exp over consecutive segments of `values` of lengths `counts`, for
    the non-empty segments only (a ball query's kernels per pose, flattened)."""
    has = counts > 0
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[has]
    mx = np.maximum.reduceat(values, starts)
    mx_safe = np.where(np.isfinite(mx), mx, 0.0)
    sums = np.add.reduceat(np.exp(values - np.repeat(mx_safe, counts[has])), starts)
    with np.errstate(divide="ignore"):
        return np.asarray(mx_safe + np.log(sums))


def _logsumexp_rows(a: FloatArray) -> FloatArray:
    mx = a.max(axis=-1)
    mx_safe = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):
        return np.asarray(mx_safe + np.log(np.exp(a - mx_safe[..., None]).sum(axis=-1)))
