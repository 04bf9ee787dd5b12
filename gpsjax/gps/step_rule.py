"""The step rule: keep the new policy or not, the next step's size, and the data buffer.

Pure functions of the iteration's state, its improvement (``gpsjax.gps.improve``) and its
rollouts (``gpsjax.gps.collect``'s dict, from the simulator or from the host).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gpsjax import health
from gpsjax.control.controller import Trajectory
from gpsjax.gps.config import GPSConfig
from gpsjax.gps.improve import Improvement
from gpsjax.gps.problem import Problem, rollout_cost
from gpsjax.gps.state import GPSState, has_eval_cost, insert_rollouts


def adjust_step(step_mult, predicted, actual, lo: float, hi: float):
    """The step multiplier after an iteration (Levine & Abbeel 2014; cbfinn/gps's MDGPS):
    x predicted / (2 (predicted - actual)), that factor clipped to [0.1, 5], the result to
    [lo, hi]. For a quadratic model that is exact the factor is 1/2 only where the step
    overshot its optimum (actual = 0 at twice the best step); a step that did as the model
    said (actual = predicted) grows by 5, one that made things worse (actual < 0) shrinks.
    All [N] (or scalars)."""
    mult = predicted / (2.0 * jnp.maximum(predicted - actual, 1e-4))
    return jnp.clip(step_mult * jnp.clip(mult, 0.1, 5.0), lo, hi)


def compares_on_one_draw(config: GPSConfig) -> bool:
    """Whether old and new policy are compared on one common draw (the legacy rule without
    compare_on_eval)."""
    return config.step_rule == "legacy" and not config.compare_on_eval


def rolls_out_held(config: GPSConfig) -> bool:
    """Whether collect also rolls the held policy out beside the candidate: to compare the
    two on one common draw, or (sample_held) for the data alone, so that the next fit lies
    around the policy kept whichever rule compares them. The KL rule keeps every step unless
    reject_worse, so only then can the held policy differ from the one whose data to fit."""
    if config.step_rule == "legacy":
        return not config.compare_on_eval or config.sample_held
    return config.sample_held and config.reject_worse


def accepts(config: GPSConfig, cmp_new, old_cost, predicted, sample_step=False):
    """Whether the candidate is kept -> []: its summed cost cmp_new [N] at most the held
    policy's old_cost [N] (reject_worse; without it every step is kept), and, with
    reject_predicted_worse, the model's predicted improvement [N] summed over the conditions
    positive (a NaN is not) unless the candidate is the sample-based step (sample_step: [],
    no model's step)."""
    keep = (jnp.sum(cmp_new) <= jnp.sum(old_cost)) | (not config.reject_worse)
    if config.reject_predicted_worse:
        keep = keep & ((jnp.sum(predicted) > 0.0) | sample_step)
    return keep


def decide(problem: Problem, config: GPSConfig, state: GPSState, imp: Improvement, r: dict) -> dict:
    """Keep or not, and the next step's size -> dict of accept [], eta [N], step_mult [N],
    new_cost, old_cost (what new_cost was compared with), eval_cost, actual [N], and
    held_draw_cost [N] (the held policy's cost on new_cost's draw; None unless rolled out)."""
    Xn, Un = r["X"], r["U"]
    new_cost = rollout_cost(problem, Xn[:, :1], Un[:, :1])[:, 0]
    held_draw_cost = None
    if r["old"] is not None:
        Xo, Uo, _ = r["old"]
        held_draw_cost = rollout_cost(problem, Xo[:, :1], Uo[:, :1])[:, 0]
    eval_cost = jnp.mean(r["eval_cost"], axis=1)  # [N] over the D fixed draws
    # the held policy has an eval cost once an iteration kept one (the initial one has none;
    # under the one-draw rule the first iterations may keep it)
    evaluated = has_eval_cost(state)
    held = jnp.where(evaluated, state.held_cost, eval_cost)  # [N] on the eval draws
    actual = held - eval_cost  # [N] measured improvement (0 until evaluated: not measured)
    if compares_on_one_draw(config):
        cmp_new, old_cost = new_cost, held_draw_cost
        if config.sample_step_after > 0:  # a sample step, which no model vouches for, must
            # beat the held policy over the D eval draws (one draw kept steps that were worse
            # there; RESULTS.md); it is only tried once the held policy has an eval cost
            cmp_new = jnp.where(imp.sample_step, eval_cost, cmp_new)
            old_cost = jnp.where(imp.sample_step, held, old_cost)
    elif held_draw_cost is not None:  # on the eval draws; the initial policy on the common draw
        cmp_new = jnp.where(evaluated, eval_cost, new_cost)
        old_cost = jnp.where(evaluated, held, held_draw_cost)
    else:  # (the first candidate is kept: there is nothing to compare it with)
        cmp_new, old_cost = eval_cost, held
    accept = accepts(config, cmp_new, old_cost, imp.predicted_improvement, imp.sample_step)
    if config.step_rule == "legacy":
        # a rejected step failed as a whole: every condition's next step is smaller
        better = (cmp_new < old_cost) & accept
        eta = jnp.clip(jnp.where(better, state.eta / config.eta_factor, state.eta * config.eta_factor),
                       config.eta_min, config.eta_max)
        step_mult = state.step_mult
    else:
        eta = imp.infos["eta"][-1]
        measured = evaluated
        if held_draw_cost is not None:  # (reject_worse) the initial policy, never evaluated,
            # was compared on the common draw: the step's measured improvement is there
            actual = jnp.where(evaluated, actual, held_draw_cost - new_cost)
            measured = True
        step_mult = jnp.where(measured,
                              adjust_step(state.step_mult, imp.predicted_improvement, actual,
                                          config.step_mult_min, config.step_mult_max), state.step_mult)
    return {"accept": accept, "eta": eta, "step_mult": step_mult, "new_cost": new_cost,
            "old_cost": old_cost, "eval_cost": eval_cost, "actual": actual,
            "held_draw_cost": held_draw_cost}


def step_rule(problem: Problem, config: GPSConfig, state: GPSState, imp: Improvement, r: dict, key):
    """The next state (key: its key) and the iteration's metrics, from the improvement imp
    and the rollouts r (collect's dict)."""
    d = decide(problem, config, state, imp, r)
    accept = d["accept"]
    Xn, Un, errors = r["X"], r["U"], r["errors"]
    pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(accept, x, y), a, b)
    params, opt_state = pick((imp.params, imp.opt_state), (state.params, state.opt_state))
    if r["old"] is not None:  # the held policy's rollouts too (rolls_out_held)
        Xo, Uo, err_o = r["old"]
        nominal = pick(Trajectory(X=Xn[:, 0], U=Un[:, 0]), Trajectory(X=Xo[:, 0], U=Uo[:, 0]))
        errors = jnp.where(accept, errors, err_o)
        if config.sample_held:  # only the kept policy's rollouts: the next fit is around it
            X_in, U_in = pick(Xn, Xo), pick(Un, Uo)
        else:
            X_in, U_in = jnp.concatenate([Xo, Xn], 1), jnp.concatenate([Uo, Un], 1)
    else:  # a rejected step keeps the old nominal; the new rollouts are data either way
        nominal = pick(Trajectory(X=Xn[:, 0], U=Un[:, 0]), state.nominal)
        X_in, U_in = Xn, Un
    held_cost = jnp.where(accept, d["eval_cost"], state.held_cost)  # on the eval draws
    held_eval_errors = jnp.where(accept, r["eval_errors"], state.held_eval_errors)
    held_since = jnp.where(accept, state.count, state.held_since)  # its rollouts start here
    held_by_sample = jnp.where(accept, imp.sample_step, state.held_by_sample)
    # newest last: the new policy's rollouts are what fit_recent sees first
    bX, bU, valid, count = insert_rollouts(state.X, state.U, state.valid, state.count, X_in, U_in)
    new = state.replace(X=bX, U=bU, valid=valid, count=count,
                        nominal=nominal, dynamics=imp.dynamics, prior=imp.prior,
                        trajectory=imp.trajectory, controller=imp.controller, eta=d["eta"],
                        step_mult=d["step_mult"], held_cost=held_cost,
                        held_eval_errors=held_eval_errors, held_since=held_since,
                        held_by_sample=held_by_sample, params=params,
                        opt_state=opt_state, key=key, iteration=state.iteration + 1)
    return new, iteration_metrics(config, state, imp, r, d, errors, held_eval_errors)


def iteration_metrics(config: GPSConfig, state: GPSState, imp: Improvement, r: dict, d: dict, errors,
                      held_eval_errors) -> dict:
    """The iteration's metrics (all arrays; see the comments) and its health."""
    accept, new_cost, old_cost, infos = d["accept"], d["new_cost"], d["old_cost"], imp.infos
    held_draw = d["held_draw_cost"]
    metrics = {
        "errors_g": errors,  # [N] true grams poured - target, one noise-free rollout (fresh draw)
        "eval_errors_g": held_eval_errors,  # [N, D] the held policy on the run's fixed eval draws
        "candidate_eval_errors_g": r["eval_errors"],  # [N, D] the new policy's, kept or not
        "cost": jnp.mean(new_cost if held_draw is None else jnp.where(accept, new_cost, held_draw)),  # errors_g's
        "cost_old": jnp.mean(old_cost),  # the old policy's: same rig keys, or on the eval draws
        "eval_cost": d["eval_cost"],  # [N] the new policy's mean cost over the eval draws
        "accepted": accept,  # [] whether the new policy replaced the old one
        "sample_step": jnp.asarray(imp.sample_step),  # [] whether it was the sample-based step
        "predicted_improvement": imp.predicted_improvement,  # [N] of the task cost, under the model
        "actual_improvement": d["actual"],  # [N] on the eval draws (0 before one kept: not measured)
        "step_mult": d["step_mult"],  # [N] the KL rule's multipliers for the next iteration
        "kl": infos["kl"][-1],  # [N] the last step's KL to pi_old along its trajectory
        "ilqg_cost_before": infos["cost_before"][0],  # [N], under the model, first inner step
        "ilqg_cost_after": infos["cost_after"][-1],  # [N], last inner step
        "ilqg_status": jnp.max(infos["status"], axis=0),  # [N] worst status over inner steps
        "policy_loss": imp.fits["final_loss"][-1],
        "eta": d["eta"],  # [N] trust-region weights (kl: solved this iteration; legacy: for the next)
        "em_iterations": imp.em_iterations,  # [N] EM iterations of the prior fits ([] if shared)
    }
    metrics.update(health.iteration_health(  # statuses and the non-finite quantities
        state=state, dynamics=imp.dynamics, trajectory=imp.trajectory, controller=imp.controller,
        params=imp.params, fits=imp.fits, costs=(new_cost, old_cost, d["eval_cost"]),
        errors=(errors, r["eval_errors"])))
    return metrics
