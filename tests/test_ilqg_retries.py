"""iLQG's regularization retries, batched on the lanes that need them (gpsjax.control.lanes), against
the ladder of single tries written out as a loop, lane by lane."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.control.cost import quadratize
from gpsjax.control.ilqg import STATUS_FAILED, STATUS_OK, STATUS_REGULARIZED, ILQGConfig, backward_pass
from test_ilqg import close, lq_cost, random_lq


_one_try = jax.jit(backward_pass, static_argnums=3)


def ladder(dyn, qc, cfg):
    """The retries as a loop of one-try passes: reg_0 = reg_init, then x reg_factor (at least
    reg_min, at most reg_max) after each failure, until a try succeeds, fails at reg_max or is
    the max_tries-th. (the final try's pass, tries, reg)"""
    reg = cfg.reg_init
    for i in range(cfg.max_tries):
        bp = _one_try(dyn, qc, reg, dataclasses.replace(cfg, max_tries=1))
        if bool(bp.ok) or reg >= cfg.reg_max or i == cfg.max_tries - 1:
            return bp, i + 1, reg
        reg = min(max(reg * cfg.reg_factor, cfg.reg_min), cfg.reg_max)


# the defaults (12 tries); a reg_max reached before max_tries (0, 1e-6, 1e-6 x 10 (a rounding below
# 1e-5), 1e-5: exhausted at try 4 of 5)
@pytest.mark.parametrize("cfg", [ILQGConfig(), ILQGConfig(max_tries=5, reg_max=1e-5)])
def test_batched_retries_equal_the_ladder(cfg):
    # 2 x 5 lanes: Quu positive definite (one try), indefinite (some rungs up), NaN (every try fails)
    shifts = [0.0, -6.0, -3.0, -9.0, 0.0, -6.0, -1.5, 0.0, -4.0, -6.0]
    Ps = [random_lq(200 + i, uu_shift=s) for i, s in enumerate(shifts)]
    dx = Ps[0]["X"].shape[1]
    qcs = [quadratize(lq_cost(P["C"], P["c"], dx), P["traj"].X, P["traj"].U) for P in Ps]
    qcs[3] = qcs[3].replace(luu=qcs[3].luu.at[1].set(jnp.nan))
    stack = lambda *xs: jax.tree.map(lambda *a: jnp.reshape(jnp.stack(a), (2, 5) + a[0].shape), *xs)
    dyn, qc = stack(*[P["dyn"] for P in Ps]), stack(*qcs)
    got = jax.jit(jax.vmap(jax.vmap(lambda d, q: backward_pass(d, q, config=cfg))))(dyn, qc)
    statuses = set()
    for i, (P, q) in enumerate(zip(Ps, qcs)):
        want, tries, reg = ladder(P["dyn"], q, cfg)
        lane = jax.tree.map(lambda a: np.asarray(a)[i // 5, i % 5], got)
        assert int(lane.tries) == tries and bool(lane.ok) == bool(want.ok), (i, int(lane.tries), tries)
        assert np.isclose(float(lane.reg), reg, rtol=1e-12)
        for name in ("K", "k", "Vx", "Vxx", "v", "Q_uu", "dV", "expected_improvement"):
            close(getattr(lane, name), getattr(want, name), 1e-10)
        status = STATUS_FAILED if not want.ok else STATUS_REGULARIZED if reg > cfg.reg_init else STATUS_OK
        assert int(lane.status) == status
        statuses.add((status, tries))
    # the lanes did cover each case: first try, retried to success (the defaults), to failure
    assert {STATUS_OK, STATUS_FAILED} <= {s for s, _ in statuses}
    if cfg == ILQGConfig():
        assert max(t for s, t in statuses if s == STATUS_REGULARIZED) > 2
    else:
        assert (STATUS_FAILED, 4) in statuses
