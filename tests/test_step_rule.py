"""The KL step rule (gps.step_rule="kl"): the step adjustment by hand, the bound on the
tiny configuration; sample_held's data (apart from test_experiment.py so that pytest-xdist can run
the two files on different workers)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax import gps
from test_experiment import GPS
from toy_rig import MAX_COMMAND, toy_programs

# The KL rule's configuration of both KL tests below (one program, traced and compiled once):
# under reject_worse, so that it also keeps or rejects its steps by their measured cost.
KL = dataclasses.replace(GPS, step_rule="kl", inner_steps=1, lam=0.0, reject_worse=True,
                         eta_min=1e-2, eta_max=1e6, kl_step=0.5)

# ----------------------------------------------------------------------------- the KL step rule


def test_adjust_step_by_hand():
    """Levine & Abbeel's step adjustment on cases worked by hand: a step that did as its
    model said grows by the cap 5, one at twice the optimum (actual 0) halves, a worse one
    shrinks to the floor 0.1, [lo, hi] bounds it, and it finds the best step of its model."""
    pred = jnp.array([10.0, 10.0, 10.0, 10.0, 4.0])
    act = jnp.array([10.0, 0.0, -90.0, 7.5, 4.0])
    got = np.asarray(gps.adjust_step(jnp.ones(5), pred, act, 0.1, 10.0))
    # 10 / (2 * 1e-4) -> 5; 10 / 20; 10 / 200 -> 0.1; 10 / 5 = 2; as the model said -> 5
    np.testing.assert_allclose(got, [5.0, 0.5, 0.1, 2.0, 5.0])
    assert float(gps.adjust_step(jnp.asarray(4.0), 1.0, 1.0, 0.1, 10.0)) == 10.0  # capped at hi
    # the rule's model: the predicted improvement is linear in the step, b s, the actual
    # one falls short by a quadratic, b s - c s^2, best at s* = b / (2 c); one observation
    # at any s (within the clip) moves the step to s*
    b, c = 10.0, 8.0
    for s in (0.7, 1.0, 1.5):
        new = float(gps.adjust_step(jnp.asarray(s), b * s, b * s - c * s**2, 1e-4, 10.0))
        assert new == pytest.approx(b / (2 * c), rel=1e-12)


def test_kl_rule_step_stays_within_its_bound():
    """Three iterations of the KL rule on the tiny configuration (the toy rig: the rule does
    not see what the rig is): every condition's step is within kl_step * step_mult of
    pi_old (the bisection's 2 % on eta aside, from the feasible side), eta in [eta_min,
    eta_max], the iteration reports what it predicted, and each iteration's step multipliers
    are the last ones adjusted by what it predicted and measured."""
    cfg = KL
    progs = toy_programs(cfg)
    st = progs.init(jax.random.PRNGKey(0))
    for _ in range(3):
        new, mm = progs.iteration(st)
        kl, eta = np.asarray(mm["kl"]), np.asarray(mm["eta"])
        bound = cfg.kl_step * np.asarray(st.step_mult)
        free = eta <= cfg.eta_min * (1 + 1e-12)  # the bound is not active
        assert np.all((kl <= bound * (1 + 1e-9)) | (eta >= cfg.eta_max)), (kl, bound, eta)
        assert np.all(kl[free] <= bound[free] + 1e-12)
        assert np.all((eta >= cfg.eta_min) & (eta <= cfg.eta_max))
        assert np.all(np.isfinite(np.asarray(mm["predicted_improvement"])))
        want = gps.adjust_step(st.step_mult, mm["predicted_improvement"], mm["actual_improvement"],
                               cfg.step_mult_min, cfg.step_mult_max)
        np.testing.assert_allclose(np.asarray(new.step_mult), np.asarray(want), rtol=1e-12)
        assert not np.allclose(np.asarray(new.step_mult), np.asarray(st.step_mult))  # it did adjust
        st = new


def test_accepts_by_hand():
    """The keep decision: the summed cost (reject_worse), and with reject_predicted_worse the
    summed predicted improvement too (a diverged inner loop's is hugely negative; NaN too)."""
    base = dataclasses.replace(GPS, reject_worse=True, reject_predicted_worse=False)
    guard = dataclasses.replace(base, reject_predicted_worse=True)
    cheaper, dearer = (jnp.array([1.0, 2.0]), jnp.array([2.0, 2.0])), (jnp.array([3.0, 2.0]), jnp.array([2.0, 2.0]))
    up, down, nan = jnp.array([5.0, -1.0]), jnp.array([1e13, -4e13]), jnp.array([1.0, jnp.nan])
    assert bool(gps.accepts(base, *cheaper, down)) and not bool(gps.accepts(base, *dearer, up))
    assert bool(gps.accepts(guard, *cheaper, up))
    assert not bool(gps.accepts(guard, *cheaper, down)) and not bool(gps.accepts(guard, *cheaper, nan))
    assert not bool(gps.accepts(guard, *dearer, up))
    free = dataclasses.replace(guard, reject_worse=False)  # every step, unless the model says worse
    assert bool(gps.accepts(free, *dearer, up)) and not bool(gps.accepts(free, *dearer, down))


# ----------------------------------------------------------------------------- the data of the fit

@pytest.mark.parametrize("rule", ["legacy", "legacy_on_eval", "kl_reject"])
def test_sample_held_adds_only_the_kept_policys_rollouts(rule):
    """sample_held: every iteration adds 1 + S rollouts, all of the policy it keeps (the
    candidate if accepted, the held one if not): the newest noise-free one is that
    policy's own rollout (its commands are the kept network at its states) and the nominal,
    so the next dynamics fit lies around the next pi_old. The rejected candidates are the
    case that matters (an accepted one's rollouts were added before, too): some occur.
    With compare_on_eval, and with the KL rule under reject_worse, the same data, and the
    step is kept exactly when the candidate's summed mean cost over the eval draws is at
    most the held policy's there."""
    from gpsjax.policy import policy_apply

    on_eval = rule != "legacy"
    cfg = dataclasses.replace(GPS, sample_held=True, compare_on_eval=rule == "legacy_on_eval")
    if rule == "kl_reject":
        cfg = KL
        assert cfg.sample_held and not cfg.compare_on_eval and gps.rolls_out_held(cfg)
    S = cfg.samples_per_iteration
    progs = toy_programs(cfg)
    step = progs.iteration
    st = progs.init(jax.random.PRNGKey(0))
    seen = set()
    for i in range(3):
        if rule == "kl_reject" and i == 2:  # on this toy every KL step improves: a held policy
            # recorded as costing nothing makes the next candidate the worse one
            st = st.replace(held_cost=jnp.zeros_like(st.held_cost))
        new, m = step(st)
        seen.add(bool(m["accepted"]))
        if on_eval and i == 0:  # the initial policy, never evaluated, is compared with the
            # candidate on the common draw (cost_old: its cost there), not on the eval draws
            assert float(m["cost_old"]) != pytest.approx(float(np.mean(m["eval_cost"])), rel=1e-6)
            assert float(m["cost"]) <= float(m["cost_old"]) * (1 + 1e-12)
            if rule == "kl_reject":  # and the step adapts to the improvement measured there
                assert np.all(np.asarray(m["actual_improvement"]) != 0.0)
                want = gps.adjust_step(st.step_mult, m["predicted_improvement"], m["actual_improvement"],
                                       cfg.step_mult_min, cfg.step_mult_max)
                np.testing.assert_allclose(np.asarray(new.step_mult), np.asarray(want), rtol=1e-12)
        if on_eval and np.all(np.isfinite(np.asarray(st.held_eval_errors))):  # (before: the
            # initial policy, never evaluated, compared on the common draw)
            kept = float(np.sum(np.asarray(m["eval_cost"]))) <= float(np.sum(np.asarray(st.held_cost)))
            assert bool(m["accepted"]) == kept
            want = np.where(kept, np.asarray(m["eval_cost"]), np.asarray(st.held_cost))
            np.testing.assert_array_equal(np.asarray(new.held_cost), want)
        assert np.all(np.asarray(new.count - st.count) == 1 + S)
        # the held policy's rollouts start where the kept one's were written (fit_held)
        np.testing.assert_array_equal(np.asarray(new.held_since),
                                      np.asarray(st.count if bool(m["accepted"]) else st.held_since))
        newest = gps.newest_rollouts(new.X, new.count, 1 + S)  # [N, 1+S, T+1, dx], newest first
        newest_U = gps.newest_rollouts(new.U, new.count, 1 + S)
        X0, U0 = newest[:, S], newest_U[:, S]  # the noise-free one is written first
        np.testing.assert_array_equal(np.asarray(X0), np.asarray(new.nominal.X))
        want = np.clip(np.asarray(jax.vmap(jax.vmap(lambda x: policy_apply(new.params, x)))(X0[:, :-1])),
                       -MAX_COMMAND, MAX_COMMAND)
        np.testing.assert_allclose(np.asarray(U0), want, rtol=0, atol=1e-9)
        # the noisy ones are the same policy's, with noise: their commands differ from it
        assert np.abs(np.asarray(newest_U[:, :S]) - want[:, None]).max() > 1e-3
        st = new
    assert False in seen, seen


def test_fit_window_by_hand():
    """fit_held's window: the held policy's own rollouts (count - held_since), at least
    fit_recent and at most fit_held; off (fit_held <= fit_recent) it is fit_recent."""
    count, since = jnp.array([40, 40, 40, 12]), jnp.array([35, 25, 0, 12])
    on = dataclasses.replace(GPS, fit_recent=5, fit_held=20, max_rollouts=30)
    np.testing.assert_array_equal(np.asarray(gps.fit_window(on, count, since)), [5, 15, 20, 5])
    for held in (0, 5):
        off = dataclasses.replace(on, fit_held=held)
        np.testing.assert_array_equal(np.asarray(gps.fit_window(off, count, since)), [5] * 4)
    for bad, match in ((31, "fit_held=31: must be at most max_rollouts=30"), (-1, "fit_held=-1")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(on, fit_held=bad)


def test_fit_window_per_condition_is_each_conditions_own_fit():
    """A window per condition ([N]) fits each condition as the same window for all would:
    condition c with window w_c is the fit with w_c everywhere, and a window holds the newest
    w rollouts (recent_mask, by hand)."""
    cfg = dataclasses.replace(GPS, sample_held=True)
    st = toy_programs(cfg).init(jax.random.PRNGKey(0))  # the initial rollouts only
    N = st.count.shape[0]
    windows = np.array([2, 4, 6] * N)[:N]
    key = jax.random.PRNGKey(3)
    fit = jax.jit(lambda w: gps.fit_local_dynamics(st.X, st.U, st.valid, st.count, key, cfg, None, w)[0])
    per = fit(jnp.asarray(windows))
    for w in sorted(set(windows)):
        same = fit(jnp.full((N,), w))
        c = windows == w
        for a, b in zip(jax.tree.leaves(per), jax.tree.leaves(same)):
            np.testing.assert_allclose(np.asarray(a)[c], np.asarray(b)[c], rtol=1e-12, atol=1e-12)
    # recent_mask by hand: M = 5 slots, 7 written (newest in slot 1), windows 2 and 4
    got = gps.recent_mask(jnp.ones((2, 5), bool), jnp.array([7, 7]), jnp.array([2, 4]))
    np.testing.assert_array_equal(np.asarray(got), [[1, 1, 0, 0, 0], [1, 1, 0, 1, 1]])


def test_state_trust_region_by_hand_and_it_binds():
    """The state trust region's cost term and the fitted spread against NumPy on random
    inputs; on the toy, the inner loop's plans stay closer to the fitted rollouts' mean (in
    their units) with state_trust than without, at the same eta."""
    from gpsjax.gps.improve import state_deviation_cost, state_inv_var

    rng = np.random.default_rng(7)
    R, T, dx = 5, 6, 4
    X = rng.normal(size=(R, T + 1, dx))
    X[:, 0, 2] = 1.5  # a state all rollouts share at t = 0: floored, not infinite
    var_t, pooled = X.var(0), X.reshape(-1, dx).var(0)
    want = 1.0 / np.maximum(var_t, 1e-2 * pooled + 1e-12)
    got = np.asarray(state_inv_var(jnp.asarray(X)))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert np.isfinite(got).all() and got[0, 2] == pytest.approx(1.0 / (1e-2 * pooled[2] + 1e-12))
    ref, x, u = rng.normal(size=(T + 1, dx)), rng.normal(size=dx), rng.normal(size=2)
    l = lambda x, u, t: jnp.sum(u**2) + t
    c = state_deviation_cost(l, jnp.asarray(ref), jnp.asarray(want), 0.3)
    for t in (0, 3, T):
        assert float(c(jnp.asarray(x), jnp.asarray(u), t)) == pytest.approx(
            u @ u + t + 0.3 * np.sum((x - ref[t]) ** 2 * want[t]), rel=1e-12)

    cfg = dataclasses.replace(GPS, inner_steps=2)
    progs = toy_programs(cfg)  # (init and the fit do not see state_trust)
    st = progs.init(jax.random.PRNGKey(0))
    st = st.replace(eta=jnp.full_like(st.eta, 30.0))
    dyn, _, _ = progs.fit_dynamics(st, jax.random.PRNGKey(1))
    window = gps.newest_rollouts(st.X, st.count, cfg.fit_recent)
    inv = jax.vmap(state_inv_var)(window)

    def deviation(trust):  # the plans' mean squared deviation from the data's mean, in its units
        inner = toy_programs(dataclasses.replace(cfg, state_trust=trust)).inner_loop
        traj = inner(st, dyn, jax.random.PRNGKey(2))[0]
        return float(jnp.mean((traj.X - window.mean(1)) ** 2 * inv))

    d0, d10 = deviation(0.0), deviation(10.0)
    assert d10 < 0.5 * d0, (d0, d10)
    with pytest.raises(ValueError, match="state_trust=1.0: only the legacy step rule"):
        dataclasses.replace(GPS, step_rule="kl", state_trust=1.0)
    with pytest.raises(ValueError, match="state_trust=-1"):
        dataclasses.replace(GPS, state_trust=-1.0)


# ----------------------------------------------------------------------------- a known optimum


def _lq_problem(seed, T=8, dx=3, du=2):
    """A random linear system (exact model, no noise), a quadratic cost, a linear pi_old and
    its nominal rollout, with the NumPy float64 Riccati optimum of the task cost from x0."""
    from gpsjax.control.controller import Trajectory
    from gpsjax.dynamics import LinearGaussianDynamics
    from gpsjax.gps.problem import PolicyNetwork, Problem

    rng = np.random.default_rng(seed)
    A = np.eye(dx) + 0.3 * rng.standard_normal((dx, dx))
    B = rng.standard_normal((dx, du))
    Q, R = np.diag(rng.uniform(0.5, 2.0, dx)), np.diag(rng.uniform(0.1, 1.0, du))
    Qf = 10.0 * Q
    x0 = rng.standard_normal(dx)
    K0 = 0.1 * rng.standard_normal((du, dx))  # pi_old(x) = K0 x

    def cost(x, u, t):
        run = x @ jnp.asarray(Q) @ x + u @ jnp.asarray(R) @ u
        return jnp.where(t == T, x @ jnp.asarray(Qf) @ x, run)

    def simulate(gain, offset):  # u_t = offset[t] + gain[t] x_t on the true system -> X, U
        X, U = [x0], []
        for t in range(T):
            U.append(offset[t] + gain[t] @ X[-1])
            X.append(A @ X[-1] + B @ U[-1])
        return np.array(X), np.array(U)

    def true_cost(X, U):
        return sum(X[t] @ Q @ X[t] + U[t] @ R @ U[t] for t in range(T)) + X[T] @ Qf @ X[T]

    P = Qf  # the Riccati recursion: J*(x0) = x0' P_0 x0
    for _ in range(T):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A + B @ K)
    Xn, Un = simulate(np.repeat(K0[None], T, 0), np.zeros((T, du)))
    F = jnp.asarray(np.repeat(np.concatenate([A, B], 1)[None], T, 0))
    dyn = LinearGaussianDynamics(F=F, f=jnp.zeros((T, dx)), Sigma=jnp.repeat(1e-9 * jnp.eye(dx)[None], T, 0),
                                 x0_mean=jnp.asarray(x0), x0_cov=1e-9 * jnp.eye(dx))
    problem = Problem(cost=cost, conditions=jnp.zeros(1), T=T, du=du, obs_dim=dx, max_command=1e3,
                      initial_controller=None, policy=PolicyNetwork())
    pi_old = lambda x, t: jnp.asarray(K0) @ x
    return dict(problem=problem, dyn=dyn, nominal=Trajectory(X=jnp.asarray(Xn), U=jnp.asarray(Un)),
                pi_old=pi_old, simulate=simulate, true_cost=true_cost,
                old_cost=true_cost(Xn, Un), optimum=x0 @ P @ x0)


def test_kl_step_on_a_linear_quadratic_system():
    """The KL rule's step (improve._bounded_step) on an exact linear model of a random linear
    system: with a loose bound it reaches the float64 Riccati optimum; with a tight one the
    bound holds and it improves less; in both its predicted improvement is the exact one (the
    returned controller simulated on the true system in NumPy)."""
    from gpsjax.control.cost import total_cost
    from gpsjax.gps.improve import _bounded_step

    lq = _lq_problem(0)
    cfg = gps.GPSConfig(step_rule="kl", inner_steps=1, lam=0.0, reject_worse=False,
                        eta_min=1e-9, eta=1e-9, eta_max=1e6, explore_std=0.05)
    step = jax.jit(lambda bound: _bounded_step(lq["problem"], cfg, lq["pi_old"], lq["pi_old"],
                                               lq["dyn"], lq["nominal"], 0.0, bound))

    def improvement_and_kl(bound):
        """The step within bound -> (its exact improvement, its KL), checking its prediction."""
        tr, ctrl, info = step(jnp.asarray(bound))
        X, U = lq["simulate"](np.asarray(ctrl.K), np.asarray(ctrl.k))
        actual = lq["old_cost"] - lq["true_cost"](X, U)
        predicted = lq["old_cost"] - float(total_cost(lq["problem"].cost, tr.X, tr.U))
        np.testing.assert_allclose(np.asarray(tr.X), X, rtol=1e-8, atol=1e-8)  # forecast = truth
        assert predicted == pytest.approx(actual, rel=1e-8, abs=1e-8)
        kl = float(info["kl"])
        assert kl <= bound * (1 + 1e-9)
        return actual, kl

    free, free_kl = improvement_and_kl(1e9)
    tight, tight_kl = improvement_and_kl(0.1 * free_kl)  # a tenth of the unconstrained step's KL
    # the kept step is the chosen eta's, which spends the bound (eta_max's would stay at pi_old)
    assert tight_kl > 0.5 * 0.1 * free_kl, (tight_kl, free_kl)
    assert lq["old_cost"] - free == pytest.approx(lq["optimum"], rel=1e-6)  # the LQ optimum
    assert 0.0 < tight < free  # a bounded step improves, less than the free one
    # a NaN bound (a NaN step multiplier) keeps the bisection's bracket finite: a finite step
    tr, _, info = step(jnp.asarray(jnp.nan))
    assert cfg.eta_min <= float(info["eta"]) <= cfg.eta_max and np.all(np.isfinite(np.asarray(tr.X)))
