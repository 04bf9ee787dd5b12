"""EM for the Gaussian mixture: monotone, recovers a known mixture, agrees with scikit-learn,
honours weights and masks, survives tiny and degenerate data, jit == eager."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from gpsjax.dynamics import GMM, fit_gmm, weighted_standardizer

fit = jax.jit(fit_gmm, static_argnames=("num_components", "num_iters", "kmeans_iters"))

# Three components with unlike scales per dimension (grams beside radians).
SCALES = np.array([1.0, 100.0, 0.1])
TRUE_MEANS = np.array([[0.0, 0.0, 0.0], [6.0, -5.0, 4.0], [-6.0, 5.0, 5.0]]) * SCALES
TRUE_WEIGHTS = np.array([0.5, 0.3, 0.2])


def _true_covs(rng):
    covs = []
    for _ in range(3):
        A = rng.normal(size=(3, 3))
        C = A @ A.T / 3 + 0.3 * np.eye(3)
        covs.append(C * np.outer(SCALES, SCALES))
    return np.stack(covs)


def _sample_mixture(rng, n, covs):
    comp = rng.choice(3, size=n, p=TRUE_WEIGHTS)
    L = np.linalg.cholesky(covs)[comp]
    return TRUE_MEANS[comp] + np.einsum("nij,nj->ni", L, rng.normal(size=(n, 3)))


def _mean_loglik(data, gmm, weights=None):
    """Independent weighted mean log-likelihood of a mixture, with SciPy."""
    w = np.ones(len(data)) if weights is None else np.asarray(weights)
    live = np.asarray(gmm.weights) > 0
    logp = np.stack(
        [
            np.log(gmm.weights[k]) + multivariate_normal(gmm.means[k], gmm.covs[k]).logpdf(data)
            for k in np.flatnonzero(live)
        ],
        axis=1,
    )
    return np.sum(w * logsumexp(logp, axis=1)) / np.sum(w)


@pytest.fixture(scope="module")
def mixture_data():
    rng = np.random.default_rng(0)
    covs = _true_covs(rng)
    return _sample_mixture(rng, 3000, covs), covs


def test_loglik_never_decreases_and_is_the_returned_mixtures():
    # Overlapping components, so that EM has climbing to do.
    rng = np.random.default_rng(15)
    centers = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 1.5, 0.0]])
    data = centers[rng.integers(0, 3, 600)] + rng.normal(size=(600, 3)) * [1.0, 0.7, 0.5]
    data = data * SCALES
    for K, seed in [(3, 1), (5, 2)]:
        gmm, ll = fit(data, jax.random.key(seed), num_components=K, num_iters=40, ridge=1e-6, kmeans_iters=0)
        ll = np.asarray(ll)
        assert ll.shape == (40,)
        assert np.all(np.diff(ll) >= -1e-9 * np.abs(ll[1:])), np.diff(ll).min()
        assert ll[-1] > ll[0] + 1e-3, (ll[0], ll[-1])
        np.testing.assert_allclose(ll[-1], _mean_loglik(data, gmm), rtol=1e-10)


def test_recovers_known_three_component_mixture(mixture_data):
    data, covs = mixture_data
    gmm, _ = fit(data, jax.random.key(3), num_components=3, num_iters=60, ridge=1e-6)  # same compile as below
    z_true = TRUE_MEANS / SCALES
    z_fit = np.asarray(gmm.means) / SCALES
    rows, cols = linear_sum_assignment(((z_true[:, None] - z_fit[None]) ** 2).sum(-1))
    S = np.outer(SCALES, SCALES)
    np.testing.assert_allclose(z_fit[cols], z_true[rows], atol=0.1)
    np.testing.assert_allclose(np.asarray(gmm.covs)[cols] / S, covs[rows] / S, atol=0.15)
    np.testing.assert_allclose(np.asarray(gmm.weights)[cols], TRUE_WEIGHTS[rows], atol=0.03)


def test_final_loglik_within_one_percent_of_sklearn(mixture_data):
    from sklearn.mixture import GaussianMixture

    data, _ = mixture_data
    sk = GaussianMixture(3, covariance_type="full", random_state=0, max_iter=500, tol=1e-10).fit(data)
    sk_ll = sk.score(data)
    _, ll = fit(data, jax.random.key(4), num_components=3, num_iters=60, ridge=1e-6)
    assert abs(sk_ll) > 1.0  # a relative comparison is meaningful
    assert abs(float(ll[-1]) - sk_ll) <= 0.01 * abs(sk_ll), (float(ll[-1]), sk_ll)


def _ridged_closed_form(x, w, ridge):
    """One Gaussian: weighted mean and ML covariance + ridge * s_d^2 (NumPy)."""
    mu = np.sum(w[:, None] * x, 0) / w.sum()
    d = x - mu
    cov = (w[:, None] * d).T @ d / w.sum()
    return mu, cov + ridge * np.diag(np.diag(cov))


def test_one_component_is_the_weighted_closed_form_and_masked_garbage_is_ignored():
    rng = np.random.default_rng(5)
    N, D, ridge = 40, 4, 1e-3
    x = rng.normal(size=(N, D)) * np.array([1.0, 300.0, 0.01, 5.0]) + 50.0
    w = rng.uniform(0.2, 3.0, size=N)
    w[::5] = 0.0
    garbage = x.copy()
    garbage[::5] = np.array([np.nan, 1e30, -np.inf, 0.0])
    mu, cov = _ridged_closed_form(x[w > 0], w[w > 0], ridge)
    for data in (x, garbage):
        gmm, ll = fit(data, jax.random.key(0), num_components=1, num_iters=3, ridge=ridge, weights=w)
        np.testing.assert_allclose(gmm.weights, [1.0], rtol=1e-12)
        np.testing.assert_allclose(gmm.means[0], mu, rtol=1e-10)
        np.testing.assert_allclose(gmm.covs[0], cov, rtol=1e-9, atol=1e-12 * np.abs(cov).max())
        np.testing.assert_allclose(ll[-1], _mean_loglik(x[w > 0], gmm, w[w > 0]), rtol=1e-10)


def test_integer_weights_equal_repeated_rows():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(30, 3))
    reps = rng.integers(0, 4, size=30)
    g_w, ll_w = fit(x, jax.random.key(1), num_components=1, num_iters=2, ridge=1e-6, weights=reps)
    g_r, ll_r = fit(np.repeat(x, reps, 0), jax.random.key(1), num_components=1, num_iters=2, ridge=1e-6)
    for a, b in [(g_w.means, g_r.means), (g_w.covs, g_r.covs), (ll_w, ll_r)]:
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)


def test_masked_rows_have_no_influence_on_a_multi_component_fit(mixture_data):
    data, _ = mixture_data
    data = data[:300].copy()
    mask = np.ones(300)
    mask[1::3] = 0.0
    other = data.copy()
    other[1::3] = np.random.default_rng(7).normal(size=(100, 3)) * 1e6
    zeros = data.copy()
    zeros[1::3] = 0.0
    outs = [fit(d, jax.random.key(8), num_components=3, num_iters=20, ridge=1e-6, weights=mask) for d in (data, other, zeros)]
    for g, ll in outs[1:]:
        for a, b in zip(jax.tree.leaves((g, ll)), jax.tree.leaves(outs[0])):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("case", ["D_plus_1", "duplicates", "constant_column"])
def test_tiny_and_degenerate_data_stay_finite(case):
    rng = np.random.default_rng(9)
    if case == "D_plus_1":
        D = 33
        x = rng.normal(size=(D + 1, D)) * np.r_[np.full(16, 200.0), np.ones(17)]
        K = 8
    elif case == "duplicates":  # more components than distinct points: some must die and re-seed
        x = np.repeat(rng.normal(size=(2, 3)), 10, axis=0)
        K = 5
    else:
        x = rng.normal(size=(60, 4))
        x[:, 2] = 300.0
        K = 3
    gmm, ll = fit(x, jax.random.key(10), num_components=K, num_iters=15, ridge=1e-6)
    for leaf in jax.tree.leaves((gmm, ll)):
        assert np.all(np.isfinite(leaf))
    np.testing.assert_allclose(np.sum(gmm.weights), 1.0, rtol=1e-12)
    assert np.all(np.asarray(gmm.weights) > 0)
    covs = np.asarray(gmm.covs)
    np.testing.assert_allclose(covs, np.swapaxes(covs, 1, 2), rtol=0, atol=1e-12 * np.abs(covs).max())
    assert np.all(np.linalg.eigvalsh(covs) > 0)


def test_min_samples_per_component_switches_components_off():
    rng = np.random.default_rng(11)
    x = rng.normal(size=(100, 3))
    w = np.zeros(100)
    for n_valid, expect in [(50, 1), (100, 2), (100, 2)]:
        w[:] = 0.0
        w[:n_valid] = 1.0
        gmm, _ = fit(x, jax.random.key(12), num_components=4, num_iters=5, ridge=1e-6, weights=w, min_samples_per_component=40.0)
        assert np.count_nonzero(np.asarray(gmm.weights)) == expect
        assert np.all(np.isfinite(np.asarray(gmm.covs)))
    w[:] = 0.0
    w[:50] = 1.0
    gmm, _ = fit(x, jax.random.key(12), num_components=4, num_iters=5, ridge=1e-6, weights=w, min_samples_per_component=40.0)
    mu, cov = _ridged_closed_form(x[:50], np.ones(50), 1e-6)
    k = int(np.argmax(gmm.weights))
    np.testing.assert_allclose(gmm.means[k], mu, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(gmm.covs[k], cov, rtol=1e-9, atol=1e-12)


def test_jit_equals_eager_and_shapes_dtypes(mixture_data):
    data = mixture_data[0][:80]
    w = np.r_[np.ones(70), np.zeros(10)]
    g_jit, ll_jit = fit(data, jax.random.key(13), num_components=3, num_iters=2, ridge=1e-6, weights=w, kmeans_iters=2)
    with jax.disable_jit():
        g_eager, ll_eager = fit_gmm(data, jax.random.key(13), 3, 2, 1e-6, w, kmeans_iters=2)
    assert isinstance(g_jit, GMM)
    assert g_jit.weights.shape == (3,) and g_jit.means.shape == (3, 3) and g_jit.covs.shape == (3, 3, 3)
    assert ll_jit.shape == (2,)
    for leaf in jax.tree.leaves((g_jit, ll_jit)):
        assert leaf.dtype == jnp.float64
    for a, b in zip(jax.tree.leaves((g_jit, ll_jit)), jax.tree.leaves((g_eager, ll_eager))):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_standardizer_matches_numpy():
    rng = np.random.default_rng(14)
    x = rng.normal(size=(20, 3)) * [1.0, 250.0, 0.0] + [0.0, 100.0, 7.0]
    w = rng.uniform(0, 2, 20)
    c, s = weighted_standardizer(jnp.asarray(x), jnp.asarray(w))
    np.testing.assert_allclose(c, np.average(x, axis=0, weights=w), rtol=1e-12)
    sd = np.sqrt(np.average((x - np.average(x, axis=0, weights=w)) ** 2, axis=0, weights=w))
    np.testing.assert_allclose(s[:2], sd[:2], rtol=1e-12)
    assert s[2] == 1.0  # no spread: divided by 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_components=0), "num_components"),
        (dict(num_components=2.5), "num_components"),
        (dict(num_iters=0), "num_iters"),
        (dict(ridge=0.0), "ridge"),
        (dict(ridge=-1e-3), "ridge"),
        (dict(weights=np.ones(7)), "weights"),
        (dict(min_samples_per_component=-1.0), "min_samples_per_component"),
    ],
)
def test_bad_input_raises(kwargs, match):
    args = dict(data=np.zeros((10, 2)), key=jax.random.key(0), num_components=2, num_iters=3, ridge=1e-6)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        fit_gmm(**args)
    with pytest.raises(ValueError, match="data"):
        fit_gmm(np.zeros(10), jax.random.key(0), 2, 3, 1e-6)


def _standardized(data):
    return (data - data.mean(0)) / data.std(0)


def test_warm_start_equals_sklearn_from_the_same_mixture(mixture_data):
    """EM started from a given mixture (GPS's warm start) is scikit-learn's EM started from
    the same weights, means and precisions: the same mixture after 5 iterations. On
    standardized data the relative ridge is sklearn's absolute reg_covar."""
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    data = _standardized(mixture_data[0])
    rng = np.random.default_rng(21)
    init = GMM(weights=jnp.asarray([0.4, 0.35, 0.25]), means=jnp.asarray(data[rng.choice(len(data), 3)]),
               covs=jnp.asarray(np.tile(np.eye(3), (3, 1, 1)) * rng.uniform(0.5, 2.0, (3, 1, 1))))
    gmm, ll, iters = jax.jit(lambda d, k, i: fit_gmm(d, k, 3, 5, 1e-6, init=i, return_iterations=True))(
        data, jax.random.key(0), init)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk = GaussianMixture(3, covariance_type="full", max_iter=5, tol=0.0, reg_covar=1e-6,
                             weights_init=np.asarray(init.weights), means_init=np.asarray(init.means),
                             precisions_init=np.linalg.inv(np.asarray(init.covs))).fit(data)
    assert int(iters) == 5
    np.testing.assert_allclose(np.asarray(gmm.weights), sk.weights_, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(gmm.means), sk.means_, atol=1e-9)
    np.testing.assert_allclose(np.asarray(gmm.covs), sk.covariances_, atol=1e-9)
    np.testing.assert_allclose(float(ll[-1]), _mean_loglik(data, gmm), rtol=1e-10)


def test_convergence_test_stops_early_and_changes_nothing_beyond_tol(mixture_data):
    """With tol, EM stops once an iteration gains less than tol: well before the cap on
    well-separated data, with exactly the mixture of tol = 0 run for that many iterations,
    loglik padded with its final value, and a final loglik within 100 tol of the cap's."""
    data = mixture_data[0]
    run = jax.jit(lambda n, tol: fit_gmm(data, jax.random.key(3), 3, n, 1e-6, tol=tol, return_iterations=True),
                  static_argnums=(0, 1))
    gmm, ll, iters = run(200, 1e-6)
    n = int(iters)
    assert 2 <= n < 100, n
    ll = np.asarray(ll)
    assert np.all(ll[n - 1:] == ll[-1]) and abs(ll[n - 1] - ll[n - 2]) < 1e-6
    fixed, ll_fixed, it_fixed = run(n, 0.0)
    assert int(it_fixed) == n
    for a, b in zip(jax.tree.leaves(gmm), jax.tree.leaves(fixed)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    _, ll_cap, it_cap = run(200, 0.0)
    assert int(it_cap) == 200
    assert abs(float(ll_cap[-1]) - ll[-1]) < 1e-4


def test_stacked_log_probs_equal_scipy_and_the_per_component_form(monkeypatch, mixture_data):
    """component_log_probs' two forms (stacked: the GPU's, one matmul for all components;
    per component: the CPU's) against SciPy's logpdf on random means and covariances, one of
    them nearly singular (condition 1e8); second_moments' two forms (the M-step's) against a
    NumPy loop; and EM with both stacked forms forced on this CPU fits the mixture the
    per-component forms fit."""
    from gpsjax.dynamics import component_log_probs, second_moments
    from gpsjax.dynamics import gaussian as gaussian_module

    rng = np.random.default_rng(31)
    N, K, D = 200, 4, 7
    x, means = rng.normal(size=(N, D)) * 3, rng.normal(size=(K, D))
    A = rng.normal(size=(K, D, D))
    covs = A @ np.swapaxes(A, 1, 2) / D + 1e-3 * np.eye(D)
    u = rng.normal(size=D)
    covs[1] = np.eye(D) * 1e-8 + np.outer(u, u) + 1e-2 * np.diag(rng.uniform(size=D))
    ref = np.stack([multivariate_normal(means[k], covs[k]).logpdf(x) for k in range(K)], axis=1)
    for stacked in (False, True):
        got = np.asarray(jax.jit(lambda a, b, c: component_log_probs(a, b, c, stacked=stacked))(x, means, covs))
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))
    r = rng.dirichlet(np.ones(K), size=N) * rng.uniform(0, 2, size=(N, 1))  # weighted responsibilities
    ref = np.stack([sum(r[n, k] * np.outer(x[n], x[n]) for n in range(N)) for k in range(K)])
    for stacked in (False, True):
        got = np.asarray(jax.jit(lambda a, b: second_moments(a, b, stacked=stacked))(r, x))
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(ref)))

    data = mixture_data[0][:1000]
    run = lambda: jax.jit(lambda d: fit_gmm(d, jax.random.key(4), 3, 20, 1e-6))(data)
    per_component = run()
    monkeypatch.setattr(gaussian_module, "_stacked_default", lambda: True)
    stacked = run()
    for a, b in zip(jax.tree.leaves(per_component), jax.tree.leaves(stacked)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("tol", [1e-6, 0.0])  # the while loop, and the fori_loop of a fixed count
def test_every_em_carry_starts_computed_from_the_data(mixture_data, tol):
    """Each initial carry of EM's loop is computed from the data (zeros + 0 * f(data)), so that
    under vmap every carry is batched from the start and the loop's batching rule needs no
    extra rounds of its fixed point (its test reads the log-likelihoods: all carries end up
    batched). Checked by following the jaxpr's data flow from the data to the loop's operands."""
    import jax.extend.core

    from conftest import jaxpr_dependents

    data = jnp.asarray(mixture_data[0][:60])
    closed = jax.make_jaxpr(lambda x: fit_gmm(x, jax.random.key(0), 3, 5, 1e-6, tol=tol))(data)
    depends = jaxpr_dependents(closed.jaxpr, closed.jaxpr.invars)
    em = [eqn for eqn in closed.jaxpr.eqns if eqn.primitive.name in ("while", "scan")][-1]  # (k-means' first)
    if em.primitive.name == "while":
        carries = em.invars[em.params["cond_nconsts"] + em.params["body_nconsts"]:]
    else:
        n = em.params["num_consts"]  # (past fori_loop's own counter, which nothing batches)
        carries = em.invars[n + 1:n + em.params["num_carry"]]
    assert len(carries) >= 6
    free = [i for i, v in enumerate(carries) if isinstance(v, jax.extend.core.Literal) or v not in depends]
    assert free == [], free


def test_components_from_counts_the_components_from_one_there():
    """components_from = P: one component at P points, one more every
    min_samples_per_component beyond (the count against its closed form), all K past that."""
    rng = np.random.default_rng(13)
    x = rng.normal(size=(250, 3))
    w = np.zeros(250)
    for n_valid, expect in [(50, 1), (90, 1), (129, 1), (130, 2), (170, 3), (250, 4)]:
        w[:] = 0.0
        w[:n_valid] = 1.0
        gmm, _ = fit(x, jax.random.key(12), num_components=4, num_iters=5, ridge=1e-6, weights=w,
                     min_samples_per_component=40.0, components_from=90.0)
        assert expect == min(4, max(1, (n_valid - 90) // 40 + 1))
        assert np.count_nonzero(np.asarray(gmm.weights)) == expect, n_valid
        assert np.all(np.isfinite(np.asarray(gmm.covs)))
    with pytest.raises(ValueError, match="components_from"):
        fit_gmm(x, jax.random.key(0), 2, 3, 1e-6, components_from=-1.0)
