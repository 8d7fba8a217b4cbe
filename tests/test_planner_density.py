"""Object density (planner/density.py): eq. 2, 3 of the paper."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate
from scipy.special import ive

from rpgrip.planner.density import (
    ObjectDensity,
    PoseDensityStack,
    log_gaussian,
    log_vmf_antipodal,
    sample_vmf4,
    vmf4_log_normaliser,
)
from rpgrip.planner.errors import DensityError
from rpgrip.planner.features import SurfaceFeatures
from rpgrip.planner.query import (
    _log_curvature_match,
    _row_searchsorted,
    _sample_rows,
    rotation_quaternions,
)


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    x = rng.normal(size=(n, 4))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_position_and_curvature_gaussians_normalise() -> None:
    s = 0.005
    g = np.linspace(-8 * s, 8 * s, 161)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    pts = np.stack([x, y, z], axis=-1) + 0.001
    vol = np.exp(log_gaussian(pts, [0.001, 0.001, 0.001], s)).sum() * (g[1] - g[0]) ** 3
    assert vol == pytest.approx(1.0, abs=1e-6)
    sr = 10.0
    g2 = np.linspace(-80.0, 80.0, 801)
    a, b = np.meshgrid(g2, g2, indexing="ij")
    area = np.exp(log_gaussian(np.stack([a, b], -1), [0.0, 0.0], sr)).sum() * (g2[1] - g2[0]) ** 2
    assert area == pytest.approx(1.0, abs=1e-6)


def test_vmf_normalises_on_s3_monte_carlo() -> None:
    rng = np.random.default_rng(0)
    mu = _unit(rng, 1)[0]
    q = _unit(rng, 400_000)
    for kappa in (1.0, 5.0):
        mean = np.exp(log_vmf_antipodal(q, mu, kappa)).mean() * 2 * np.pi**2
        assert mean == pytest.approx(1.0, rel=0.02)


@pytest.mark.parametrize("kappa", [0.5, 20.0, 200.0, 2000.0])
def test_vmf_normalises_on_s3_quadrature(kappa: float) -> None:
    # On S^3 a function of t = q.mu integrates as 4 pi int_{-1}^{1} f(t) sqrt(1 - t^2) dt.
    mu = np.array([0.0, 0.0, 0.0, 1.0])

    def f(t: float) -> float:
        q = np.array([np.sqrt(1 - t * t), 0.0, 0.0, t])
        return float(np.exp(log_vmf_antipodal(q, mu, kappa))) * 4 * np.pi * np.sqrt(1 - t * t)

    pts = [1 - 10 / kappa, -1 + 10 / kappa] if kappa > 10 else None
    total, _ = integrate.quad(f, -1, 1, points=pts, limit=200)
    assert total == pytest.approx(1.0, rel=1e-6)


def test_vmf_normaliser_matches_plain_formula_and_is_stable() -> None:
    for kappa in (0.1, 3.0, 50.0):
        plain = np.log(kappa / (4 * np.pi**2 * ive(1, kappa) * np.exp(kappa)))
        assert vmf4_log_normaliser(kappa) == pytest.approx(plain, rel=1e-12)
    assert np.isfinite(vmf4_log_normaliser(1e5))
    with pytest.raises(DensityError):
        vmf4_log_normaliser(0.0)


def test_vmf_is_antipodally_symmetric() -> None:
    rng = np.random.default_rng(1)
    q, mu = _unit(rng, 1000), _unit(rng, 1000)
    a = log_vmf_antipodal(q, mu, 200.0)
    assert np.allclose(a, log_vmf_antipodal(-q, mu, 200.0))
    assert np.allclose(a, log_vmf_antipodal(q, -mu, 200.0))


@pytest.mark.parametrize("kappa", [2.0, 200.0])
def test_vmf_samples_have_the_mean_resultant_of_kappa(kappa: float) -> None:
    rng = np.random.default_rng(2)
    mu = np.tile(_unit(rng, 1), (40_000, 1))
    s = sample_vmf4(mu, kappa, rng)
    assert np.allclose(np.linalg.norm(s, axis=1), 1.0)
    t = np.einsum("ij,ij->i", s, mu)
    expected = ive(2, kappa) / ive(1, kappa)  # A_4(kappa) = I_2 / I_1
    assert t.mean() == pytest.approx(expected, abs=4 * t.std() / np.sqrt(t.size))
    # the directions orthogonal to mu are isotropic: their mean is ~0
    perp = s - t[:, None] * mu
    assert np.abs(perp.mean(axis=0)).max() < 0.02


def _density(rng: np.random.Generator, n: int = 50, **kw: float) -> ObjectDensity:
    return ObjectDensity(
        rng.uniform(-0.02, 0.02, (n, 3)),
        _unit(rng, n),
        rng.normal(20, 5, (n, 2)),
        rng.uniform(0.5, 1.5, n),
        **kw,
    )


def test_samples_follow_the_density() -> None:
    rng = np.random.default_rng(3)
    d = _density(rng, 20)
    s = d.sample(40_000, rng)
    counts = np.bincount(s.index, minlength=len(d)) / 40_000
    assert np.abs(counts - d.weights).max() < 0.01
    dp = s.p - d.p[s.index]
    assert np.mean(np.sum(dp**2, 1)) == pytest.approx(3 * d.sigma_p**2, rel=0.03)
    dr = s.r - d.r[s.index]
    assert np.mean(np.sum(dr**2, 1)) == pytest.approx(2 * d.sigma_r**2, rel=0.03)
    t = np.abs(np.einsum("ij,ij->i", s.q, d.q[s.index]))
    assert t.mean() == pytest.approx(ive(2, d.kappa) / ive(1, d.kappa), abs=1e-3)
    assert (s.q[:, 3] >= 0).all()
    # samples sit where the density is high: far above its value at random features
    ls = d.log_density(s.p[:2000], s.q[:2000], s.r[:2000])
    lu = d.log_density(s.p[:2000], _unit(rng, 2000), s.r[:2000], cutoff=None)
    assert np.median(ls) > np.median(lu) + 10


def _plain_log_density(d: ObjectDensity, p, q, r) -> np.ndarray:
    out = []
    for pi, qi, ri in zip(p, q, r, strict=True):
        total = 0.0
        for j in range(len(d)):
            npos = np.exp(-np.sum((pi - d.p[j]) ** 2) / (2 * d.sigma_p**2)) / (
                (2 * np.pi * d.sigma_p**2) ** 1.5
            )
            c4 = d.kappa / (4 * np.pi**2 * ive(1, d.kappa) * np.exp(d.kappa))
            theta = c4 * 0.5 * (np.exp(d.kappa * qi @ d.q[j]) + np.exp(-d.kappa * qi @ d.q[j]))
            ncur = np.exp(-np.sum((ri - d.r[j]) ** 2) / (2 * d.sigma_r**2)) / (
                2 * np.pi * d.sigma_r**2
            )
            total += d.weights[j] * npos * theta * ncur
        out.append(np.log(total))
    return np.array(out)


def test_batched_evaluation_equals_plain_formula() -> None:
    rng = np.random.default_rng(4)
    d = _density(rng, 30, kappa=20.0, sigma_p=0.01)  # moderate: the plain form stays finite
    s = d.sample(40, rng)
    plain = _plain_log_density(d, s.p, s.q, s.r)
    assert np.allclose(d.log_density(s.p, s.q, s.r, cutoff=None), plain, rtol=1e-10)
    assert np.allclose(d.log_density(s.p, s.q, s.r, cutoff=8.0), plain, atol=1e-8)
    assert np.allclose(d.log_density(s.p, -s.q, s.r), d.log_density(s.p, s.q, s.r))


def test_far_queries_and_large_kappa_are_stable() -> None:
    rng = np.random.default_rng(5)
    d = _density(rng, 30, kappa=5000.0)
    far = np.full((3, 3), 10.0)
    out = d.log_density(far, _unit(rng, 3), np.zeros((3, 2)))
    assert np.all(out == -np.inf)
    s = d.sample(100, rng)
    assert np.isfinite(d.log_density(s.p, s.q, s.r)).all()
    assert np.isfinite(d.log_density(s.p, s.q, s.r, cutoff=None)).all()


def test_from_features_and_bad_arguments() -> None:
    rng = np.random.default_rng(6)
    n = 10
    q = _unit(rng, n)
    f = SurfaceFeatures(p=rng.normal(size=(n, 3)), q=q, r=np.zeros((n, 2)), normals=q[:, :3])
    d = ObjectDensity.from_features(f)
    assert len(d) == n and np.allclose(d.weights, 0.1)
    assert d.log_density_features(f).shape == (n,)
    with pytest.raises(DensityError):
        ObjectDensity(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 2)))
    with pytest.raises(DensityError):
        ObjectDensity(f.p, f.q[:5], f.r)
    with pytest.raises(DensityError):
        ObjectDensity(f.p, f.q, f.r, weights=-np.ones(n))
    with pytest.raises(DensityError):
        ObjectDensity(f.p, f.q, f.r, sigma_p=0.0)
    with pytest.raises(DensityError):
        d.log_density(np.full((2, 3), np.nan), q[:2], np.zeros((2, 2)))
    with pytest.raises(DensityError):
        d.sample(-1, rng)


def _pose_sum(d: ObjectDensity, p: np.ndarray, q: np.ndarray, cutoff: float) -> np.ndarray:
    """log sum_j w_j N3 Theta over kernels within the joint cutoff, pair by pair."""
    dp2 = ((p[:, None, :] - d.p[None]) ** 2).sum(-1) / d.sigma_p**2
    t = np.abs(q @ d.q.T)
    metric = dp2 + 2.0 * d.kappa * (1.0 - t)
    lk = (
        np.log(d.weights)[None]
        + log_gaussian(p[:, None, :], d.p[None], d.sigma_p)
        + log_vmf_antipodal(q[:, None, :], d.q[None], d.kappa)
    )
    lk = np.where(metric <= cutoff**2, lk, -np.inf)
    mx = lk.max(axis=1)
    ok = np.isfinite(mx)
    out = np.full(len(p), -np.inf)
    out[ok] = mx[ok] + np.log(np.exp(lk[ok] - mx[ok, None]).sum(axis=1))
    return out


def test_pose_density_stack_matches_the_pairwise_sum() -> None:
    """k-nearest pass, ball fallback (crowded kernels) and the position-cell filter
    give the plain sum over the kernels inside the cutoff."""
    rng = np.random.default_rng(11)
    dens = []
    # The last two: more than 64 and more than 512 kernels in reach (the second
    # k-nearest pass and the ball fallback), orientations about one mean.
    for n, spread, conc in (
        (300, 0.02, 0),
        (50, 0.005, 0),
        (800, 0.003, 2000),
        (3000, 0.001, 3000),
    ):
        q = _unit(rng, n) if not conc else sample_vmf4(np.tile(_unit(rng, 1), (n, 1)), conc, rng)
        w = rng.uniform(0.5, 1.5, n)
        dens.append(ObjectDensity(rng.normal(scale=spread, size=(n, 3)), q, np.zeros((n, 2)), w))
    stack = PoseDensityStack(dens)
    which = rng.integers(4, size=800)
    k = np.array([rng.integers(len(dens[i])) for i in which])
    p = np.array([dens[i].p[j] for i, j in zip(which, k, strict=True)])
    p += rng.normal(scale=0.006, size=p.shape)
    p[:50] += 0.3  # far from every kernel
    q = sample_vmf4(np.array([dens[i].q[j] for i, j in zip(which, k, strict=True)]), 60.0, rng)
    got = stack.log_density(p, q, which)
    for i, d in enumerate(dens):
        sel = which == i
        want = _pose_sum(d, p[sel], q[sel], 4.0)
        assert np.array_equal(np.isfinite(got[sel]), np.isfinite(want))
        fin = np.isfinite(want)
        assert fin.sum() > 20
        np.testing.assert_allclose(got[sel][fin], want[fin], rtol=0, atol=1e-9)
        np.testing.assert_allclose(d.log_pose_density(p[sel], q[sel]), got[sel], atol=1e-12)
    assert np.isneginf(got[:50]).all()


def test_rotation_quaternions_match_scipy() -> None:
    from scipy.spatial.transform import Rotation

    r = Rotation.random(2000, random_state=3)
    want = r.as_quat()
    want[want[:, 3] < 0] *= -1.0
    np.testing.assert_allclose(rotation_quaternions(r.as_matrix()), want, atol=1e-12)


def test_row_searchsorted_is_numpy_searchsorted_per_row() -> None:
    rng = np.random.default_rng(4)
    for width in (1, 2, 7, 64, 515):
        cum = np.cumsum(rng.random((30, width)) * (rng.random((30, width)) < 0.7), axis=1)
        rows = rng.integers(30, size=400)
        target = rng.uniform(-0.1, 1.1, size=400) * cum[rows, -1]
        target[:20] = cum[rows[:20], rng.integers(width, size=20)]  # ties: side="right"
        want = [np.searchsorted(cum[i], t, side="right") for i, t in zip(rows, target, strict=True)]
        assert np.array_equal(_row_searchsorted(cum, rows, target), want)


def test_sample_rows_draws_follow_the_row_probabilities() -> None:
    rng = np.random.default_rng(4)
    lm = rng.normal(size=(3, 40)) * 2.0
    lm[:, 7] = -np.inf  # a zero-weight kernel is never drawn
    lm[:, -1] = -np.inf  # nor a trailing one (u * total rounding up)
    lm[2, :] = -np.inf
    lm[2, 5] = 3.0  # a row with one possible kernel
    rows = np.repeat(np.arange(3), 200_000)
    k = _sample_rows(lm, rows, np.random.default_rng(5))
    for i in range(3):
        p = np.exp(lm[i] - lm[i].max())
        p /= p.sum()
        got = np.bincount(k[rows == i], minlength=40) / 200_000
        assert got[p == 0].sum() == 0
        # Multinomial frequencies: within 5 standard deviations of p.
        np.testing.assert_array_less(np.abs(got - p), 5.0 * np.sqrt(p * (1 - p) / 200_000) + 1e-12)
        # And as a whole: the chi-square statistic of 38 free cells.
        if i < 2:
            e = p[p > 0] * 200_000
            chi2 = (((got[p > 0] * 200_000) - e) ** 2 / e).sum()
            assert chi2 < 75.0  # p ~ 1e-4 for 38 degrees of freedom


def test_curvature_match_equals_the_plain_formula() -> None:
    from types import SimpleNamespace

    rng = np.random.default_rng(6)
    k = 300
    w = rng.random(k)
    w[3] = 0.0
    dens = ObjectDensity(rng.normal(size=(k, 3)), _unit(rng, k), rng.normal(size=(k, 2)) * 150.0, w)
    r = rng.normal(size=(500, 2)) * 150.0
    with np.errstate(divide="ignore"):
        want = np.log(dens.weights)[None, :] + log_gaussian(
            r[:, None, :], dens.r[None, :, :], dens.sigma_r
        )
    model = SimpleNamespace(density=dens)
    got = _log_curvature_match(model, r)  # type: ignore[arg-type]
    fin = np.isfinite(want)
    assert np.array_equal(np.isfinite(got), fin)
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-9, atol=1e-9)
    got32 = _log_curvature_match(model, r, np.float32)  # type: ignore[arg-type]
    np.testing.assert_allclose(got32[fin], want[fin], rtol=0, atol=2e-3)


def test_pose_stack_cell_filter_keeps_every_pose_with_a_kernel_in_reach() -> None:
    """The position-cell filter: a pose within the cutoff (in position) of one of
    its density's kernels is never in a false cell; most far ones are."""
    rng = np.random.default_rng(12)
    dens = [
        ObjectDensity(rng.normal(scale=s, size=(n, 3)), _unit(rng, n), np.zeros((n, 2)))
        for n, s in ((40, 0.01), (300, 0.03))
    ]
    stack = PoseDensityStack(dens)
    cutoff = 4.0
    lo, cell, occ = stack._occupied(cutoff)
    which = rng.integers(2, size=20000)
    k = np.array([rng.integers(len(dens[i])) for i in which])
    u = rng.normal(size=(20000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = rng.uniform(0.0, 12.0, size=20000)[:, None]  # sigma_p units
    x = np.array([dens[i].p[j] / dens[i].sigma_p for i, j in zip(which, k, strict=True)])
    x += u * r
    c = np.clip(np.floor((x - lo) / cell).astype(np.intp), 0, np.asarray(occ.shape[1:]) - 1)
    kept = occ[which, c[:, 0], c[:, 1], c[:, 2]]
    near = np.array(
        [
            np.min(np.linalg.norm(dens[i].p / dens[i].sigma_p - xi, axis=1)) <= cutoff
            for i, xi in zip(which, x, strict=True)
        ]
    )
    assert near.sum() > 1000 and (~near).sum() > 1000
    assert kept[near].all()
    assert (~kept[~near]).mean() > 0.5
