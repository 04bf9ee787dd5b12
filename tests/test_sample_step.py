"""The sample-based step (gps.sample_step_after): PI2's cost-to-go, weights and change against
float64 NumPy on fresh random inputs, the step on a bandit with a known optimum, and the
iteration on the toy rig (when it is used, that it is what the iteration keeps, the guard)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax import gps
from gpsjax.control.cost import stage_costs, total_cost
from test_experiment import GPS
from toy_rig import toy_gps


def _np_weights(S, mask, h):
    """PI2's weights, one t at a time in plain NumPy loops."""
    R, T = S.shape
    w = np.zeros((R, T))
    for t in range(T):
        s = S[mask, t]
        z = (s - s.min()) / max(s.max() - s.min(), 1e-12)
        e = np.exp(-h * z)
        w[mask, t] = e / e.sum()
    return w


@pytest.mark.parametrize("seed", [0, 1])
def test_pi2_against_numpy(seed):
    rng = np.random.default_rng(seed)
    R, T, du = 7, 5, 2
    c = rng.normal(size=(R, T + 1)) ** 2
    want_S = np.array([[c[i, t:].sum() for t in range(T)] for i in range(R)])
    S = np.asarray(gps.cost_to_go(jnp.asarray(c)))
    np.testing.assert_allclose(S, want_S, rtol=1e-12)
    mask = rng.random(R) < 0.7
    mask[0] = True
    w = np.asarray(gps.pi2_weights(jnp.asarray(S), jnp.asarray(mask), 10.0))
    np.testing.assert_allclose(w, _np_weights(S, mask, 10.0), rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(w.sum(0), 1.0, rtol=1e-12)
    assert np.all(w[~mask] == 0.0)
    # the best rollout at t weighs e^h times the worst
    for t in range(T):
        s = np.where(mask, S[:, t], np.nan)
        assert w[np.nanargmin(s), t] / w[np.nanargmax(s), t] == pytest.approx(np.exp(10.0), rel=1e-9)
    eps = rng.normal(size=(R, T, du))
    got = np.asarray(gps.pi2_change(jnp.asarray(S), jnp.asarray(eps), jnp.asarray(mask), 10.0))
    np.testing.assert_allclose(got, np.einsum("rt,rtu->tu", _np_weights(S, mask, 10.0), eps), rtol=1e-12)
    # rollouts that all cost the same weigh the same
    flat = gps.pi2_weights(jnp.ones((R, T)), jnp.asarray(mask), 10.0)
    np.testing.assert_allclose(np.asarray(flat)[mask], 1.0 / mask.sum(), rtol=1e-12)


def test_stage_costs_sum_to_total_cost():
    rng = np.random.default_rng(3)
    l = lambda x, u, t: jnp.sum(x**2) * (t + 1) + jnp.sum(u**2)
    X, U = jnp.asarray(rng.normal(size=(6, 3))), jnp.asarray(rng.normal(size=(5, 2)))
    c = np.asarray(stage_costs(l, X, U))
    want = [float(np.sum(X[t] ** 2) * (t + 1) + np.sum(U[t] ** 2)) for t in range(5)] + [float(np.sum(X[5] ** 2) * 6)]
    np.testing.assert_allclose(c, want, rtol=1e-12)
    assert float(total_cost(l, X, U)) == pytest.approx(sum(want), rel=1e-12)


def test_pi2_change_descends_a_bandit_with_a_known_optimum():
    """Commands u_t = u0_t + eps_t scored by sum_t (u_t - u*_t)^2: the change points from u0
    toward u* at every t, and the step's cost is lower than u0's (its optimum: u*)."""
    rng = np.random.default_rng(4)
    R, T = 200, 6
    u0, star = rng.normal(size=(T, 1)), rng.normal(size=(T, 1))
    eps = 0.3 * rng.normal(size=(R, T, 1))
    c = np.concatenate([np.sum((u0 + eps - star) ** 2, -1), np.zeros((R, 1))], 1)
    du = np.asarray(gps.pi2_change(gps.cost_to_go(jnp.asarray(c)), jnp.asarray(eps), jnp.ones(R, bool), 10.0))
    # at the last t the cost-to-go is that step's alone: the change points at the optimum
    assert np.sign(du[-1, 0]) == np.sign(star[-1, 0] - u0[-1, 0])
    assert np.sum((u0 + du - star) ** 2) < np.sum((u0 - star) ** 2)


# 4 samples of a large noise, so that the PI2 change is large: with tiny ones the fit's own
# noise (Adam's steps of about the learning rate) exceeds it
CFG = dataclasses.replace(GPS, sample_step_after=1, samples_per_iteration=4, explore_std=0.3)


def test_config_needs_the_legacy_rule_and_sample_held():
    with pytest.raises(ValueError, match="sample_step_after=2"):
        dataclasses.replace(GPS, sample_step_after=2, step_rule="kl", lam=0.0, inner_steps=1)
    with pytest.raises(ValueError, match="sample_step_after=1"):
        dataclasses.replace(GPS, sample_step_after=1, sample_held=False)
    with pytest.raises(ValueError, match="sample_step_after"):
        dataclasses.replace(GPS, sample_step_after=-1)


def _toy_problem(cfg):
    from gpsjax.tasks.pouring import pouring_problem, tiny_configs
    from toy_rig import MAX_COMMAND, toy_rollout

    return pouring_problem(tiny_configs()[1], cfg, toy_rollout, MAX_COMMAND)


@pytest.fixture(scope="module")
def toy_run():
    """6 iterations on the toy rig under CFG -> [(state, metrics, next state)], and the same
    iterations without the option from each state (the model's candidate)."""
    fns = toy_gps(CFG)
    step = jax.jit(fns.iteration)
    base_step = jax.jit(toy_gps(dataclasses.replace(CFG, sample_step_after=0)).iteration)
    st = jax.jit(fns.init)(jax.random.PRNGKey(0))
    out = []
    for _ in range(6):
        new, m = step(st)
        out.append((st, m, new, base_step(st)[0]))
        st = new
    return out


def test_the_iteration_uses_the_sample_step_once_the_held_policy_stays(toy_run):
    """The candidate is the sample step exactly when uses_sample_step's rule says (the held
    policy's age, a chain); then the candidate (the params of an accepted one) is
    sample_step's, recomputed apart from the same state and key, and the model's guard does
    not veto it: it is kept exactly when it beats the held policy over the eval draws (it is
    tried only once the held policy has an eval cost). Otherwise it is the model's, as with the option off
    (to rounding: the compiled programs differ)."""
    problem = _toy_problem(CFG)
    per = 1 + CFG.samples_per_iteration
    alone = jax.jit(lambda st, key: gps.sample_step(problem, CFG, st, key))
    used = kept_sample = 0
    for st, m, new, new_base in toy_run:
        age = np.asarray(st.count - st.held_since)
        evaluated = bool(np.all(np.isfinite(np.asarray(st.held_eval_errors))))
        want_use = evaluated and bool(np.all(age >= CFG.sample_step_after * per)
                                      or (bool(st.held_by_sample) and np.all(age <= per)))
        assert bool(m["sample_step"]) == want_use
        if want_use:
            used += 1
            _, k_fit, _, _ = gps.iteration_keys(st)
            p_want, _, _, du = alone(st, jax.random.fold_in(k_fit, 1))
            assert float(jnp.max(jnp.abs(du))) > 1e-3  # the noisy rollouts moved the commands
            kept = float(np.sum(np.asarray(m["eval_cost"]))) <= float(np.sum(np.asarray(st.held_cost)))
            assert bool(m["accepted"]) == kept  # compared over the eval draws
            if bool(m["accepted"]):
                kept_sample += 1
                for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(p_want)):
                    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
        assert bool(new.held_by_sample) == (bool(m["accepted"]) and want_use or
                                            (not bool(m["accepted"]) and bool(st.held_by_sample)))
        if not want_use:
            for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(new_base.params)):
                # (the policy fit's Adam steps carry the programs' rounding to about 1e-10)
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-8)
    assert used >= 2 and kept_sample >= 1, (used, kept_sample)


def test_the_sample_step_moves_the_policy_by_its_change(toy_run):
    """The regression's labels are the held commands plus du_t at the held rollouts' states:
    the fitted policy's change there has the sign of du_t (on average over the rollouts) and
    follows du_t over the conditions and t (a fit of 300 steps)."""
    cfg = dataclasses.replace(CFG, policy_fit=dataclasses.replace(CFG.policy_fit, num_steps=300))
    problem = _toy_problem(cfg)
    st = toy_run[1][0]  # held for one iteration
    params, _, fit, du = jax.jit(lambda s, k: gps.sample_step(problem, cfg, s, k))(st, jax.random.PRNGKey(2))
    assert int(fit["status"]) == 0
    X = st.X[:, :, :-1]
    mask = np.asarray(gps.held_rollouts(cfg, st))
    per, M = 1 + cfg.samples_per_iteration, st.X.shape[1]
    assert np.all(mask.sum(1) == min(M, max(int(st.count[0] - st.held_since[0]), 2 * per)))
    change = np.asarray(problem.policy.apply(params, X) - problem.policy.apply(st.params, X))  # [N, M, T, du]
    du = np.asarray(du)
    assert np.abs(du).max() > 1e-2
    assert np.mean(np.einsum("nmtu,ntu->nmt", change, du)[mask]) > 0.0
    mean_change = np.array([change[n][mask[n]].mean(0) for n in range(change.shape[0])])  # [N, T, du]
    assert np.corrcoef(mean_change.ravel(), du.ravel())[0, 1] > 0.3  # (0.59 when written)


def test_uses_sample_step_by_hand():
    """After A iterations of the held policy's rollouts; right after a kept sample step;
    not after a rejected one until A again; never for a held policy without an eval cost."""
    cfg = dataclasses.replace(GPS, sample_step_after=3)  # 1 + S = 2 rollouts an iteration

    class S:  # the fields the rule reads
        def __init__(self, age, by_sample, evaluated=True):
            self.count = jnp.array([20, 20, 20])
            self.held_since = self.count - age
            self.held_by_sample = jnp.asarray(by_sample)
            self.held_eval_errors = jnp.full((3, 2), 1.0 if evaluated else jnp.nan)

    use = lambda age, b: bool(gps.uses_sample_step(cfg, S(age, b)))
    assert [use(a, False) for a in (2, 4, 5, 6, 8)] == [False, False, False, True, True]
    assert [use(a, True) for a in (2, 4, 6)] == [True, False, True]
    assert not bool(gps.uses_sample_step(cfg, S(100, False, evaluated=False)))  # the initial policy
    assert not bool(gps.uses_sample_step(GPS, S(100, True)))  # off
