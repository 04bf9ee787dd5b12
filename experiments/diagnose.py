"""What the local models predict against what the rig does, from a run's checkpoint.

    python experiments/diagnose.py runs/pour [--step 40] [--draws 8]

For every seed of the run, at checkpoint `step` (default the latest):

* **controllers on the rig**: each condition's last linear-Gaussian controller (the
  iLQG result the policy was fitted to; its mean, as `history_policy` runs it) rolled out on
  the rig under `--draws` delay draws, beside the held policy on the same draws, and the
  final error the model predicted for that controller (-r_T of its forecast); each split
  into its bias (per condition, the mean over the draws) and its spread over the draws; and
  the plan's controls u_hat played open loop (no feedback, so the delay cannot move the
  result: the rig's answer to the model's forecast);
* **the model on data**: the one-step error of the newest grams-remaining entry r of the
  fitted dynamics, on the rollouts the fit used and on the rollouts collected after it
  (the iteration's own), against the model's own standard deviation sqrt(Sigma_rr).

Without sample_held the fit used the 5 newest rollouts before the iteration's 1 + 1 + S
(held noise-free, candidate noise-free and noisy) were added; with it, the 1 + S before the
iteration's 1 + S. A model is fit for use when its error on the new rollouts is near its own
standard deviation; a controller is when its rig error is near the model's prediction.

    python experiments/diagnose.py runs/pour --refit gps.fit_recent=5,10,25

refits the checkpoint's dynamics (the fit the iteration made, from the same buffer and prior
mixture) with each value of one gps field instead, and prints the one-step error on r on
the rollouts fitted and on the new ones, as the mean over seeds: which fit generalizes;
beside it the largest spectral radius of the state part of F_t over t (a fit whose
forecasts explode has one far above 1) and the error of the model's T-step open-loop forecast
of the final r of the rollouts it fitted, from their x_0 under their own controls (what a
plan's predicted final error rests on), and of their mean; and the **plan's response**: the
change of the final error from the held policy's nominal controls to the plan's, both played
open loop on the rig (no delay can move them) against the model's open-loop forecast of that
change, as their correlation and the slope of actual on predicted over all seeds and
conditions. It is what the step was meant to improve against what it improved: a model fit
for planning has both near 1.

    python experiments/diagnose.py runs/pour --probe gps.relative_labels=false,true

runs the next iteration from the checkpoint once per value of one gps field (the same data
and key, so the same dynamics fit where the field does not touch it) and prints per seed the
candidate policy's mean |error| and summed cost on the run's eval draws beside the held
policy's: what the step did, with only that field changed. `--probe gps.eta=1e3,1e4,1e6` sets
the iteration's trust-region weight (the state's eta, every condition) to each value: how the
candidate depends on the size of the step.

    python experiments/diagnose.py runs/pour --same-delay

refits every seed on fit_recent (or --fit-rollouts) new noisy rollouts of its held policy per condition, twice:
with their scale-delay windows drawn apart (as the rig draws them) and with one window shared
by all of a condition's rollouts (a diagnostic only: no real rig can share it), and prints
each fit's one-step error and the plan's response as --refit does: whether the spread of the
delay across the fitted rollouts is what keeps the model from the rig's answer to the controls.
`--per-t 0,1` adds those seeds' shared-window fits per timestep, beside the true flow and its
spread over the rollouts.

    python experiments/diagnose.py runs/pour --reach

prints per seed how far the checkpoint's plans (the iLQG trajectories its controllers follow)
lie from the rollouts the iteration fitted its dynamics on, in those rollouts' own spread at
each t (z = |plan - their mean| / their sd), beside the same for the state's nominals (the
newest noise-free rollouts, of the policy kept): whether a plan leaves the region where its
local model was fitted.

    python experiments/diagnose.py runs/pour --sensitivity 0.05

prints per seed how the final error answers a command change at one step, u_t + delta alone,
around each condition's nominal controls played open loop: on the rig by central differences,
under the checkpoint's local model by its gradient; their correlation over (condition, t), the
slope and norm ratio of the model's on the rig's, and how often their signs agree where the
rig's answer matters: whether the model knows what the controls do.

    python experiments/diagnose.py runs/pour --replan --fit-rollouts 40 [--open-loop]

runs the next iteration's inner loop from the checkpoint twice, on the dynamics fit the run
would make and on one refitted on that many new rollouts of the held policy (with --open-loop:
of its nominal controls played with the run's noise, no feedback; --sensitivity takes the same
two options), and plays each one's controllers and candidate policy on the rig beside the held
policy: whether a better model makes a step that works.

    python experiments/diagnose.py runs/pour --initial

rebuilds every seed's initial policy (init's clone of the initial controller) and prints its
cost on the run's fixed eval draws beside the held policy's at the checkpoint: for a seed
that kept one step and froze, whether the eval draws would have kept that step too.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax import experiment as ex
from gpsjax import gps
from gpsjax.config import RigConfig, TaskConfig, from_json
from gpsjax.control.controller import Trajectory, controller_as_policy
from gpsjax.control.ilqg import model_step
from gpsjax.control.ilqg import rollout as ilqg_rollout
from gpsjax.evaluate import draw_keys
from gpsjax.gps import GPSConfig
from gpsjax.rig.rig import make_rig, rollout
from gpsjax.experiment.cli import script_start

app = typer.Typer(add_completion=False, rich_markup_mode=None)


def one_step_r_residuals(dyn, X, U):
    """The model's one-step errors on r (x[1]): X: [R, T+1, dx], U: [R, T, du] -> [R, T]."""
    XU = jnp.concatenate([X[:, :-1], U], -1)
    pred = jnp.einsum("tij,rtj->rti", dyn.F, XU) + dyn.f
    return X[:, 1:, 1] - pred[..., 1]


def one_step_r_error(dyn, X, U):
    """RMS over rollouts and t of the model's one-step error on r (x[1]). X: [R, T+1, dx]."""
    return jnp.sqrt(jnp.mean(one_step_r_residuals(dyn, X, U) ** 2))


def load_configs(run_dir: Path):
    """(rig_cfg, task_cfg, gps_cfg, seeds) of a run, from its config file alone."""
    from gpsjax.trained import run_config

    cfg = run_config(run_dir)  # in this version's layout (experiment.upgrade_config)
    return (from_json(RigConfig, cfg["rig"]), from_json(TaskConfig, cfg["task"]),
            from_json(GPSConfig, cfg["gps"]), int(cfg["experiment"]["seeds"]))


def load(run_dir: Path, step: Optional[int], configs=None):
    """(rig_cfg, task_cfg, gps_cfg, state [K, ...], step) of a run's checkpoint; configs: the
    run's load_configs, when read already."""
    rig_cfg, task_cfg, gps_cfg, K = load_configs(run_dir) if configs is None else configs
    steps = ex.checkpoint_steps(run_dir / "checkpoints")
    if not steps or (step is not None and step not in steps):
        raise FileNotFoundError(f"{str(run_dir)!r}: no checkpoint {step or ''} in its checkpoints/ "
                                f"(it has {steps or 'none'})")
    step = steps[-1] if step is None else step
    state, _ = ex._restore(ex._manager(run_dir / "checkpoints", 1000), step,
                           ex.state_shape(rig_cfg, task_cfg, gps_cfg, K))
    return rig_cfg, task_cfg, gps_cfg, state, step


def open_loop_forecast(dyn, x0, U):
    """The model's mean forecast of a rollout from x0: [dx] under its own controls U: [T, du]
    (iLQG's forward pass with no feedback) -> [T, dx], the states after each step."""
    T, dx, du = U.shape[0], x0.shape[0], U.shape[1]
    nominal = Trajectory(X=jnp.zeros((T + 1, dx), x0.dtype), U=U)
    zero = jnp.zeros((T, du, dx), U.dtype), jnp.zeros((T, du), U.dtype)
    return ilqg_rollout(model_step(dyn), x0, nominal, *zero, 0.0).X[1:]


def forecast_stats(dyn, X, U):
    """dyn of one condition, its fitted rollouts X: [R, T+1, dx], U: [R, T, du] -> [3]: the
    largest spectral radius over t of the state part of F_t; the mean |error| of the T-step
    open-loop forecast of the final r, over the rollouts, and that of their mean."""
    dx = X.shape[-1]
    rho = jnp.max(jnp.abs(jnp.linalg.eigvals(dyn.F[..., :dx])))
    pred = jax.vmap(lambda x, u: open_loop_forecast(dyn, x[0], u)[-1, 1])(X, U)
    return jnp.stack([rho, jnp.mean(jnp.abs(pred - X[:, -1, 1])), jnp.abs(jnp.mean(pred - X[:, -1, 1]))])


def seed_states(state):
    """(k, seed k's state) for every seed of a [K, ...] state."""
    for k in range(jax.tree.leaves(state)[0].shape[0]):
        yield k, jax.tree.map(lambda a: a[k], state)


def rollouts_before(st, R: int, skip: int):
    """One seed's R newest rollouts before its `skip` newest (skip = the iteration's new ones:
    those its dynamics fit used; 0: the newest) -> (X [N, R, T+1, dx], U [N, R, T, du])."""
    return tuple(gps.newest_rollouts(A, st.count, R + skip)[:, skip:] for A in (st.X, st.U))


def draw_errors(rig, n: int, policy, fill, keys):
    """The rig's final errors of `policy` from `fill` under each rig key: keys [D, 2] -> [D]."""
    return jax.vmap(lambda k: rollout(rig, policy, jnp.zeros((n, 4)), fill, k).error)(keys)


def controller_policy(ctrl, n: int):
    """A linear-Gaussian controller's mean as a rig policy on the history state."""
    return gps.history_policy(controller_as_policy(ctrl), n)


def playback(rig, n: int, U, fill, key):
    """The rig's Rollout of the controls U: [T, du] played open loop from `fill` (the history
    policy that ignores its state): no delay draw moves its true error, only the readings."""
    return rollout(rig, gps.open_loop_policy(U, n), jnp.zeros((n, 4)), fill, key)


def playback_error(rig, n: int, U, fill, key):
    """The rig's final true error (g) of the controls U: [T, du] played open loop from `fill`."""
    return playback(rig, n, U, fill, key).error


def forecast_error(dyn, x0, U):
    """The model's forecast of the final error (-r_T) of U: [T, du] open loop from x0: [dx]."""
    return -open_loop_forecast(dyn, x0, U)[-1, 1]


def plan_response(rig, n: int, dyn, nominal, plan, fill, key):
    """One condition: [4] = (rig's final error of the nominal's controls, of the plan's, the
    model's open-loop forecast of each from the nominal's x_0). nominal, plan: Trajectory
    (X [T+1, dx], U [T, du]); dyn: its fitted dynamics."""
    playback = lambda U: playback_error(rig, n, U, fill, key)
    forecast = lambda U: forecast_error(dyn, nominal.X[0], U)
    return jnp.stack([playback(nominal.U), playback(plan.U), forecast(nominal.U), forecast(plan.U)])


def control_sensitivity(rig, n: int, dyn, nominal, fill, key, delta: float):
    """One condition: (rig [T], rig read [T], model [T]): the final error's change per unit
    command u[0] at each t alone, around the nominal's controls (U [T, du]) played open loop;
    the rig's by central differences of +-delta, of the true error and of the one the last
    reading shows (-r_T, what the model forecasts: the scale's delay hides the last steps'
    pour from it), and the model's (linear in U) by the gradient of its forecast of -r_T."""
    T = nominal.U.shape[0]
    bump = delta * jnp.eye(T, dtype=nominal.U.dtype)[:, :, None] * (jnp.arange(nominal.U.shape[1]) == 0)
    both = lambda r: jnp.stack([r.error, -r.S[-1, 1]])
    plus, minus = (jax.vmap(lambda d, s=s: both(playback(rig, n, nominal.U + s * d, fill, key)))(bump)
                   for s in (1.0, -1.0))
    g = (plus - minus) / (2 * delta)  # [T, 2]
    model = jax.grad(lambda U: forecast_error(dyn, nominal.X[0], U))(nominal.U)[:, 0]
    return g[:, 0], g[:, 1], model


def sensitivity_row(g_rig, g_model) -> list[float]:
    """One seed's --sensitivity row from control_sensitivity's [N, T] pair: the correlation of
    the model's sensitivities with the rig's over (condition, t), the slope of the model's on the
    rig's (least squares through 0), their norms' ratio (model / rig) and the share of the steps
    that matter (|rig| at least a tenth of the condition's largest) where the signs agree."""
    a, b = np.ravel(g_rig), np.ravel(g_model)
    matter = np.abs(g_rig) >= 0.1 * np.abs(g_rig).max(axis=1, keepdims=True)
    return [float(np.corrcoef(a, b)[0, 1]), float(a @ b / (a @ a)), float(np.linalg.norm(b) / np.linalg.norm(a)),
            float(np.mean(np.sign(g_rig[matter]) == np.sign(g_model[matter])))]


def print_sensitivity(rig_cfg, task_cfg, gps_cfg, state, step: int, key_seed: int, delta: float,
                      fit: Optional[int] = None, open_loop: bool = False) -> None:
    """--sensitivity: per seed, the checkpoint's local models' answer to a command change at one
    step (the final error's derivative, around the nominal's controls, open loop) against the
    rig's, by control_sensitivity: whether the models know what the controls do. With fit, the
    models are refitted on that many new noisy rollouts of the held policy (fresh_fit) instead,
    with open_loop on the nominal controls played with the same noise, without feedback."""
    rig, n = make_rig(rig_cfg, task_cfg), gps_cfg.history
    fills, key = jnp.asarray(task_cfg.fills), jax.random.PRNGKey(key_seed)

    def per_seed(st):
        dyn = st.dynamics if fit is None else fresh_fit(rig, gps_cfg, st, fills, jax.random.split(key, 3),
                                                        False, fit, open_loop=open_loop)[0]
        return jax.vmap(lambda d, nom, f: control_sensitivity(rig, n, d, nom, f, key, delta))(dyn, st.nominal, fills)

    per_seed = jax.jit(per_seed)
    model = ("the checkpoint's model" if fit is None else f"a model refitted on {fit} new rollouts of "
             + ("the nominal controls, open loop, with the run's noise" if open_loop else "the held policy"))
    typer.echo(f"checkpoint {step}: d(final error)/d(u_t) around the nominal's controls, open loop; the rig's "
               f"by central differences of +-{delta:g} rad/s, {model}'s by its gradient\n")
    head = "correlation | slope (model on rig) | norm ratio (model / rig) | signs agree where it matters"
    typer.echo(f"| seed | true error: {head} | last reading's error: {head} |\n|---:|" + "---:|" * 8)
    cell = lambda r: " | ".join(f"{v:.2f}" for v in r[:3]) + f" | {r[3]:.0%}"
    rows = []
    for k, st in seed_states(state):
        g_true, g_read, g_model = [np.asarray(a) for a in per_seed(st)]
        rows.append(sensitivity_row(g_true, g_model) + sensitivity_row(g_read, g_model))
        typer.echo(f"| {k} | {cell(rows[-1][:4])} | {cell(rows[-1][4:])} |")
    m = np.mean(rows, axis=0)
    typer.echo(f"| **mean** | {cell(m[:4])} | {cell(m[4:])} |")


def response_stats(rows) -> tuple[float, float]:
    """rows: [P, 4] of plan_response -> (correlation, slope of the least-squares line) of the
    actual change e_plan - e_nom against the predicted p_plan - p_nom."""
    rows = np.asarray(rows).reshape(-1, 4)
    act, pred = rows[:, 1] - rows[:, 0], rows[:, 3] - rows[:, 2]
    return float(np.corrcoef(pred, act)[0, 1]), float(np.polyfit(pred, act, 1)[0])


def plan_reach(X, U, X_plan, U_plan, floor: float = 1e-3):
    """How far a plan goes from the rollouts it was planned on, in their own spread. X: [R, T+1,
    dx], U: [R, T, du] the fitted rollouts; X_plan: [T+1, dx], U_plan: [T, du] -> (z_u: [T],
    z_a: [T+1], d_u: [T]): |plan - the rollouts' mean| over their sd across the rollouts, of
    the command u[0] and of the newest angle x[0], at each t, and |u plan - mean| itself (rad/s).
    The sd is floored at `floor` (rad/s, rad): where the rollouts agree (a saturated command,
    the upright start) a plan off them by 1e-3 is one sd off, not infinitely many."""
    def z(a, p):
        return jnp.abs(p - a.mean(0)) / jnp.maximum(a.std(0), floor)
    return z(U[..., 0], U_plan[:, 0]), z(X[..., 0], X_plan[:, 0]), jnp.abs(U_plan[:, 0] - U[..., 0].mean(0))


def reach_row(zu_nom, zu, za, du) -> list[float]:
    """One seed's --reach row from plan_reach's arrays over its conditions ([N, T] or [N, T+1]):
    the median and largest z of the nominal's command and of the plan's, the median z of the
    plan's angle, the median |u plan - mean| (rad/s) and the share of (condition, t) where the
    plan's command lies beyond 3 sd of the rollouts'."""
    return [float(np.median(zu_nom)), float(np.max(zu_nom)), float(np.median(zu)), float(np.max(zu)),
            float(np.median(za)), float(np.median(du)), float(np.mean(zu > 3))]


def print_replan(rig_cfg, task_cfg, gps_cfg, state, step: int, key_seed: int, draws: int, fit: int,
                 open_loop: bool) -> None:
    """--replan: per seed, the next iteration's inner loop (iLQG and the policy fits, from the
    checkpoint's state and key) twice: on the dynamics fit the run would make, and on one refitted
    on `fit` new rollouts of the held policy (fresh_fit; open_loop: of its nominal controls with
    the run's noise, no feedback); each one's controllers and candidate policy on the rig under
    `draws` delay draws, beside the held policy: whether a model that knows the controls' effect
    makes a step that works."""
    from gpsjax.tasks.pouring import make_pouring

    problem = make_pouring(rig_cfg, task_cfg, gps_cfg).problem
    rig, n = make_rig(rig_cfg, task_cfg), gps_cfg.history
    fills, key = jnp.asarray(task_cfg.fills), jax.random.PRNGKey(key_seed)
    dkeys = jnp.swapaxes(draw_keys(key_seed, draws, len(task_cfg.fills)), 0, 1)  # [N, D, 2]
    on_rig = lambda pol_of, *per_condition: jnp.mean(jnp.abs(jax.vmap(
        lambda f, ks, *a: draw_errors(rig, n, pol_of(*a), f, ks))(fills, dkeys, *per_condition)))

    @jax.jit
    def per_seed(st):
        k_dyn, k_fit = gps.iteration_keys(st)[:2]
        run_dyn = gps.fit_dynamics(gps_cfg, st, k_dyn)[0]
        refit = fresh_fit(rig, gps_cfg, st, fills, jax.random.split(key, 3), False, fit, open_loop=open_loop)[0]
        out = [on_rig(lambda: gps.rig_policy(st.params, n))]
        for dyn in (run_dyn, refit):
            traj, ctrl, params, _, _, _ = gps.inner_loop(problem, gps_cfg, st, dyn, k_fit)
            out += [on_rig(lambda c: controller_policy(c, n), ctrl), on_rig(lambda: gps.rig_policy(params, n)),
                    jnp.mean(jnp.abs(traj.X[:, -1, 1]))]
        return jnp.stack(out)

    what = f"{fit} new rollouts of " + ("the nominal controls, open loop, with the run's noise" if open_loop
                                        else "the held policy")
    typer.echo(f"checkpoint {step}: the next iteration's inner loop on the run's fit and on a refit on {what}; "
               f"mean |error| (g) on the rig over {draws} delay draws per condition, and the plans' forecast\n")
    typer.echo("| seed | held policy | run's fit: controllers | candidate policy | plans' forecast | "
               "refit: controllers | candidate policy | plans' forecast |\n|---:|" + "---:|" * 7)
    rows = []
    for k, st in seed_states(state):
        rows.append(np.asarray(per_seed(st)))
        typer.echo(f"| {k} | " + " | ".join(f"{v:.2f}" for v in rows[-1]) + " |")
    typer.echo("| **mean** | " + " | ".join(f"**{v:.2f}**" for v in np.mean(rows, axis=0)) + " |")


def print_reach(gps_cfg, state, step: int, new: int) -> None:
    """--reach: per seed, how far the checkpoint's plans (the iteration's iLQG trajectories, the
    controllers' means) and, for contrast, the state's nominals (the newest noise-free rollouts,
    of the policy kept) lie from the rollouts the iteration's dynamics were fitted on."""
    R = gps_cfg.fit_recent

    @jax.jit
    def per_seed(st):
        X, U = rollouts_before(st, R, new)
        reach = jax.vmap(plan_reach)
        zu_nom, _, _ = reach(X, U, st.nominal.X, st.nominal.U)
        zu, za, du = reach(X, U, st.trajectory.X, st.trajectory.U)
        return zu_nom, zu, za, du

    typer.echo(f"checkpoint {step}: the plans and their nominals against the {R} rollouts fitted, per "
               "(condition, t); z = |value - the rollouts' mean| / their sd across the rollouts (at "
               "least 1e-3)\n")
    typer.echo("| seed | nominal's command: median z | max z | plan's command: median z | max z | "
               "plan's angle: median z | plan's command - mean: median (rad/s) | plan's command past 3 sd |\n"
               "|---:|" + "---:|" * 7)
    rows = []
    for k, st in seed_states(state):
        rows.append(reach_row(*(np.asarray(a) for a in per_seed(st))))
        typer.echo(f"| {k} | " + " | ".join(f"{v:.2f}" for v in rows[-1][:-1]) + f" | {rows[-1][-1]:.0%} |")
    m = np.mean(rows, axis=0)
    typer.echo("| **mean** | " + " | ".join(f"**{v:.2f}**" for v in m[:-1]) + f" | **{m[-1]:.0%}** |")


def refit_errors(state, gps_cfg, new: int, response, warm: bool = True):
    """Refit every seed's dynamics as the iteration did (the buffer without its `new` newest
    rollouts, the run's prior mixture) with gps_cfg: [K, 5] of the one-step r errors (RMS) on
    the fit_recent rollouts fitted and on the `new` newest, and forecast_stats on the fitted
    ones (the spectral radius as the median over conditions, the errors as their mean); and
    response (st, dyn -> plan_response rows [N, 4]) of the refit -> ([K, 5], [K, N, 4]).
    warm: EM starts from the run's mixtures (False: from k-means++, for a value that changes
    the mixtures' layout, gps.dynamics.shared_prior)."""
    @jax.jit
    def one(st):
        M = st.valid.shape[1]
        age = (st.count[:, None] - 1 - jnp.arange(M)[None]) % M
        dyn, _, _ = gps.fit_local_dynamics(st.X, st.U, st.valid & (age >= new), st.count - new,
                                           jax.random.PRNGKey(0), gps_cfg, st.prior if warm else None)
        fitted, fresh = rollouts_before(st, gps_cfg.fit_recent, new), rollouts_before(st, new, 0)
        e_fit = jax.vmap(one_step_r_error)(dyn, *fitted)
        e_new = jax.vmap(one_step_r_error)(dyn, *fresh)
        fc = jax.vmap(forecast_stats)(dyn, *fitted)  # [N, 3]
        e = jnp.concatenate([jnp.stack([jnp.sqrt(jnp.mean(e_fit**2)), jnp.sqrt(jnp.mean(e_new**2)),
                                        jnp.median(fc[:, 0])]), jnp.mean(fc[:, 1:], 0)])
        return e, response(st, dyn)
    out = [one(st) for _, st in seed_states(state)]
    return np.stack([np.asarray(e) for e, _ in out]), np.stack([np.asarray(r) for _, r in out])


def bias_spread(e):
    """errors e: [N, D] (conditions x delay draws) -> (mean over conditions of |mean over draws|,
    RMS over conditions of the sd over draws): the error the delay does not explain, and the
    error it does."""
    return np.abs(e.mean(1)).mean(), np.sqrt(np.mean(e.std(1) ** 2))


def overrides_for(path: str, value: str, gps_cfg: GPSConfig) -> list[str]:
    """The --set overrides of one --refit / --probe value: path=value, and for gps.eta (which
    a probe sets as the iteration's trust-region weight, state.eta) eta_max raised to it
    where it lies above."""
    out = [f"{path}={value}"]
    if path == "gps.eta":
        try:
            eta = float(value)
        except ValueError:
            return out  # (apply_overrides names it)
        if eta > gps_cfg.eta_max:
            out.append(f"gps.eta_max={eta!r}")
    return out


def field_values(text: str, option: str, cfgs=None) -> tuple[str, list[str]]:
    """--refit's and --probe's "gps.FIELD=V1,V2,..." -> ("gps.FIELD", ["V1", "V2", ...]); with
    cfgs (a run's rig, task and gps configs) each value is checked as an override of them.
    A BadParameter names the option and the bad value."""
    path, _, values = text.partition("=")
    if not path.startswith("gps.") or not values:
        raise typer.BadParameter(f"{text!r}: expected gps.FIELD=V1,V2,...", param_hint=f"'{option}'")
    for v in values.split(",") if cfgs is not None else ():
        try:
            ex.apply_overrides(*cfgs, overrides_for(path, v, cfgs[2]))
        except ValueError as e:
            raise typer.BadParameter(f"{path}={v}: {e}", param_hint=f"'{option}'") from None
    return path, values.split(",")


def print_refit(path: str, values: list[str], rig_cfg, task_cfg, gps_cfg, state, new: int,
                key_seed: int) -> None:
    """--refit's table: per value, refit_errors (RMS / median / mean over seeds) and the plan's
    response (response_stats over all seeds and conditions, one rig key per condition)."""
    rig, n = make_rig(rig_cfg, task_cfg), gps_cfg.history
    fills, key = jnp.asarray(task_cfg.fills), jax.random.PRNGKey(key_seed)
    response = lambda st, dyn: jax.vmap(lambda d, nom, plan, f: plan_response(rig, n, d, nom, plan, f, key))(
        dyn, st.nominal, st.trajectory, fills)
    typer.echo(f"| {path} | one-step error on r (g): fitted rollouts | new rollouts | "
               "spectral radius of F_x (max over t) | open-loop forecast of the final r, "
               "error (g) | of the rollouts' mean | plan's response: correlation | slope |\n"
               "|---|---:|---:|---:|---:|---:|---:|---:|")
    for v in values:
        _, _, cfg_v = ex.apply_overrides(rig_cfg, task_cfg, gps_cfg, [f"{path}={v}"])
        e, rows = refit_errors(state, cfg_v, new, response,
                               warm=cfg_v.dynamics.shared_prior == gps_cfg.dynamics.shared_prior)
        rms = np.sqrt(np.mean(e[:, :2] ** 2, axis=0))
        corr, slope = response_stats(rows)
        typer.echo(f"| {v} | {rms[0]:.2f} | {rms[1]:.2f} | {np.median(e[:, 2]):.2f} | "
                   f"{e[:, 3].mean():.1f} | {e[:, 4].mean():.2f} | {corr:.2f} | {slope:.2f} |")


def print_initial(run_dir, rig_cfg, task_cfg, gps_cfg, state, step: int) -> None:
    """--initial: per seed, the initial policy (init's clone of the initial controller, rebuilt
    from the run's seed) on the run's eval draws against the held policy at the checkpoint:
    their summed mean cost over the conditions and mean |error|. Where the held policy is the
    first step a seed kept, this says whether the eval draws would have kept it too."""
    from gpsjax.tasks.pouring import make_pouring
    from gpsjax.trained import run_config

    g = gps.make_gps(make_pouring(rig_cfg, task_cfg, gps_cfg).problem, gps_cfg)
    K = state.held_cost.shape[0]

    def one(key):
        st = g.init(key)
        r = g.collect(st.params, jax.random.PRNGKey(0), None, st.eval_key)  # eval rollouts: eval_key's
        return jnp.sum(jnp.mean(r["eval_cost"], 1)), jnp.mean(jnp.abs(r["eval_errors"]))

    seed = int(run_config(run_dir)["experiment"]["seed"])
    c0, e0 = (np.asarray(a) for a in jax.jit(jax.vmap(one))(ex.seed_keys(seed, K)))
    typer.echo(f"{run_dir}, checkpoint {step}: the eval draws' summed mean cost and mean |error| (g)\n")
    typer.echo("| seed | initial policy: cost | mean abs error | held policy: cost | mean abs error | "
               "initial cheaper |\n|---:|---:|---:|---:|---:|---|")
    hc, he = np.asarray(state.held_cost).sum(1), np.abs(np.asarray(state.held_eval_errors)).mean((1, 2))
    for k in range(K):
        typer.echo(f"| {seed + k} | {c0[k]:.0f} | {e0[k]:.2f} | {hc[k]:.0f} | {he[k]:.2f} | "
                   f"{'yes' if c0[k] < hc[k] else 'no'} |")


def print_probe(path: str, values: list[str], rig_cfg, task_cfg, gps_cfg, state, step: int) -> None:
    """--probe's table: the next iteration from the checkpoint (its data, its key: the same
    dynamics fit) once per value of one gps field, and per seed the candidate policy on the
    run's fixed eval draws against the held one: the step's measured effect, with nothing
    changed but that field."""
    K = state.held_cost.shape[0]
    held = np.abs(np.asarray(state.held_eval_errors)).mean((1, 2))  # [K] (NaN: never evaluated)
    hc = np.asarray(state.held_cost).sum(1)
    typer.echo(f"iteration {step + 1} from checkpoint {step}, per value of {path}: the candidate on the "
               "run's eval draws against the held policy (mean |error| g; summed mean cost)\n")
    typer.echo(f"| {path} | seed | held policy | candidate | held cost | candidate cost | candidate cheaper | "
               "kept |\n|---|---:|---:|---:|---:|---:|---|---|")
    progs, built = None, None
    for v in values:
        if path == "gps.eta":  # the weight of this iteration's step: the state's (traced, so
            # one program, with eta_max above every value, serves them all)
            st = state.replace(eta=jnp.full_like(state.eta, float(v)))
            cfg_v = dataclasses.replace(gps_cfg, eta_max=max([gps_cfg.eta_max] + [float(x) for x in values]))
        else:
            st, (_, _, cfg_v) = state, ex.apply_overrides(rig_cfg, task_cfg, gps_cfg, [f"{path}={v}"])
        if cfg_v != built:
            progs, built = ex.build_programs(rig_cfg, task_cfg, cfg_v, K, 1), cfg_v
        _, m = progs.iteration(st)
        cand = np.abs(np.asarray(m["candidate_eval_errors_g"])).mean((1, 2))
        cc = np.asarray(m["eval_cost"]).sum(1)
        kept = np.asarray(m["accepted"]).reshape(K)
        for k in range(K):
            ev = np.isfinite(held[k])  # the initial policy has no eval cost
            typer.echo(f"| {v} | {k} | {held[k]:.2f} | {cand[k]:.2f} | {hc[k]:.0f} | {cc[k]:.0f} | "
                       f"{('yes' if cc[k] < hc[k] else 'no') if ev else 'n/a (initial policy)'} | "
                       f"{'yes' if kept[k] else 'no'} |")
        ev = np.isfinite(held)
        typer.echo(f"| {v} | **all** | **{np.nanmean(held):.2f}** | **{cand.mean():.2f}** | | | "
                   f"**{int(np.sum((cc < hc) & ev))} of {int(ev.sum())}** | **{int(kept.sum())} of {K}** |")


def fresh_fit(rig, gps_cfg, st, fills, keys, shared: bool, fit: int, fresh: int = 0, open_loop: bool = False):
    """One seed's state st: `fit` + `fresh` new noisy rollouts of the held policy per condition
    (the run's exploration; delay windows drawn apart or, with shared, one per condition for all
    of them) and the dynamics fitted on the first `fit` (the run's prior mixture, its buffer plus
    them, fit_recent = fit) -> (dyn [N, ...], X [N, fit + fresh, T+1, dx], U [N, fit + fresh, T,
    du], grams poured and wrist angles [N, fit + fresh, T+1]). keys: those of the rollouts, of
    the shared windows and of the fit. open_loop: the rollouts play each condition's nominal
    controls with the run's exploration noise instead of the held policy (no feedback: the
    commands move apart from the states)."""
    from gpsjax import history

    n = gps_cfg.history
    rho = gps_cfg.explore_corr  # the run's exploration, as collect draws it
    carry0 = gps.policy_carry(n, 4, 1, rho)
    N = fills.shape[0]
    k_roll, k_reset, k_fit = keys
    keys = jax.random.split(k_roll, (N, fit + fresh))
    rkeys = jax.random.split(k_reset, N)

    def one(f, U0, k, kr):
        pol = (gps.open_loop_policy(U0, n, gps_cfg.explore_std, rho) if open_loop
               else gps.rig_policy(st.params, n, gps_cfg.explore_std, noise_corr=rho))
        r = rollout(rig, pol, carry0, f, k, kr if shared else None)
        return history.augment(r.S, n), r.U, r.poured, r.angle

    X, U, P, A = jax.vmap(lambda f, U0, ks, kr: jax.vmap(lambda k: one(f, U0, k, kr))(ks))(
        fills, st.nominal.U, keys, rkeys)
    cfg = dataclasses.replace(gps_cfg, fit_recent=fit, fit_held=0)
    bX, bU, valid, count = gps.insert_rollouts(st.X, st.U, st.valid, st.count, X[:, :fit], U[:, :fit])
    dyn, _, _ = gps.fit_local_dynamics(bX, bU, valid, count, k_fit, cfg, st.prior)
    return dyn, X, U, P, A


def delay_split_fit(rig, gps_cfg, st, fills, key, shared: bool, fit: int = 5, fresh: int = 5):
    """One seed's state st: fit the dynamics (the run's prior mixture, its buffer plus `fit`
    new rollouts, fit_recent = fit) on `fit` noisy rollouts of the held policy per condition,
    their delay windows drawn apart or, with shared, one per condition for all of them; ->
    (one-step r error on those [N], on `fresh` more drawn alike [N], the model's own sd [N],
    plan_response rows [N, 4] of the checkpoint's plan under the new fit, and per timestep:
    the one-step errors on r [N, fit + fresh, T], the grams poured [N, fit + fresh, T+1], the
    wrist angles [N, fit + fresh, T+1] and the model's sd [N, T])."""
    *keys, k_resp = jax.random.split(key, 4)
    dyn, X, U, P, A = fresh_fit(rig, gps_cfg, st, fills, keys, shared, fit, fresh)
    n = gps_cfg.history
    err_t = jax.vmap(one_step_r_residuals)(dyn, X, U)  # [N, fit + fresh, T]
    rms = lambda e: jnp.sqrt(jnp.mean(e**2, axis=(1, 2)))
    sd_t = jnp.sqrt(dyn.Sigma[:, :, 1, 1])  # [N, T]
    rows = jax.vmap(lambda d, nom, plan, f: plan_response(rig, n, d, nom, plan, f, k_resp))(
        dyn, st.nominal, st.trajectory, fills)
    return (rms(err_t[:, :fit]), rms(err_t[:, fit:]), jnp.sqrt(jnp.mean(sd_t**2, axis=1)), rows,
            (err_t, P, A, sd_t))


def per_t_rows(fit: int, err_t, P, A, sd_t) -> np.ndarray:
    """delay_split_fit's per-timestep arrays -> [T, 6]: the one-step r error (RMS over the
    conditions) on the fresh rollouts and on the fitted ones, the model's sd, the mean true
    flow (g per step), its sd over a condition's rollouts, the mean angle (rad)."""
    err_t, P, A, sd_t = (np.asarray(a) for a in (err_t, P, A, sd_t))
    flow = np.diff(P, axis=2)
    rms = lambda e: np.sqrt(np.mean(e**2, axis=(0, 1)))
    return np.stack([rms(err_t[:, fit:]), rms(err_t[:, :fit]), np.sqrt(np.mean(sd_t**2, 0)),
                     flow.mean((0, 1)), flow.std(1).mean(0), A[:, :, :-1].mean((0, 1))], 1)


def per_t_seeds(text):
    """--per-t's "0,1" -> [0, 1] (None: none); a BadParameter names a bad value."""
    if not text:
        return None
    try:
        seeds = [int(x) for x in text.split(",")]
    except ValueError:
        seeds = None
    if not seeds or min(seeds) < 0:
        raise typer.BadParameter(f"{text!r}: expected seed indices like 0,1", param_hint="'--per-t'")
    return seeds


def print_same_delay(rig_cfg, task_cfg, gps_cfg, state, step: int, key_seed: int, fit: int,
                     per_t=None) -> None:
    """--same-delay's table: per seed, the fit of delay_split_fit with the delay windows drawn
    apart (as the rig draws them) and shared: the model's one-step error and the plan's
    response (the checkpoint's plan against its nominal, open loop on the rig, against the
    new fit's forecast of that change). Where only the shared windows give a model whose
    forecast of a change of the controls holds, the spread of the delay across the fitted
    rollouts is what spoils the fit."""
    rig = make_rig(rig_cfg, task_cfg)
    fills, key = jnp.asarray(task_cfg.fills), jax.random.PRNGKey(key_seed)
    K = jax.tree.leaves(state)[0].shape[0]
    if per_t and max(per_t) >= K:
        raise typer.BadParameter(f"seed {max(per_t)}: the run has seeds 0..{K - 1}", param_hint="'--per-t'")
    fns = {sh: jax.jit(lambda st, sh=sh: delay_split_fit(rig, gps_cfg, st, fills, key, sh, fit)) for sh in (False, True)}
    typer.echo(f"checkpoint {step}: {fit} noisy rollouts of the held policy per condition "
               "refitted, delay windows drawn apart / shared; one-step error on r (g, RMS), the plan's "
               "response (correlation, slope over the conditions)\n")
    typer.echo("| seed | apart: fitted | new | own sd | correlation | slope | shared: fitted | new | own sd | "
               "correlation | slope |\n|---:|" + "---:|" * 10)
    allrows, timesteps = {False: [], True: []}, {}
    rms = lambda e: float(np.sqrt(np.mean(e**2)))
    for k in range(K):
        st = jax.tree.map(lambda a: a[k], state)
        cells = []
        for sh in (False, True):
            out = fns[sh](st)
            e_fit, e_new, sd, rows = (np.asarray(a) for a in out[:4])
            if sh and k in (per_t or ()):
                timesteps[k] = per_t_rows(fit, *out[4])
            allrows[sh].append(rows)
            cells += [rms(e_fit), rms(e_new), rms(sd), *response_stats(rows)]
        typer.echo(f"| {k} | " + " | ".join(f"{v:.2f}" for v in cells) + " |")
    tot = [response_stats(np.concatenate(allrows[sh])) for sh in (False, True)]
    typer.echo(f"| **all** | | | | **{tot[0][0]:.2f}** | **{tot[0][1]:.2f}** | | | | **{tot[1][0]:.2f}** | "
               f"**{tot[1][1]:.2f}** |")
    for k in per_t or ():  # where in time the shared-window fit misses, beside the flow
        rows = timesteps[k]
        typer.echo(f"\nseed {k}, delay windows shared, per timestep (conditions pooled):\n\n"
                   "| t | one-step error on r, new rollouts (g) | fitted ones | model's sd | true flow "
                   "(g per step) | its sd over the rollouts | angle (rad) |\n|---:|" + "---:|" * 6)
        for t, r in enumerate(rows):
            typer.echo(f"| {t} | " + " | ".join(f"{v:.2f}" for v in r) + " |")


@app.command()
def main(run_dir: Path = typer.Argument(..., metavar="RUN_DIR"),
         step: Optional[int] = typer.Option(None, min=1, help="Checkpoint (default: the latest)."),
         draws: int = typer.Option(8, min=1, help="Delay draws per condition."),
         key_seed: int = typer.Option(123, min=0, help="Seed of the delay draws."),
         refit: Optional[str] = typer.Option(None, metavar="gps.FIELD=V1,V2,...",
                                             help="Refit with each value of one gps field instead."),
         initial: bool = typer.Option(False, help="Print the initial policy's eval cost against the "
                                                  "held one's instead."),
         probe: Optional[str] = typer.Option(None, metavar="gps.FIELD=V1,V2,...",
                                             help="Run the next iteration with each value of one gps "
                                                  "field instead, and compare its candidate with the "
                                                  "held policy on the eval draws."),
         same_delay: bool = typer.Option(False, help="Refit on new rollouts of the held policy whose "
                                                     "delay windows are drawn apart and shared instead, "
                                                     "and compare the fits."),
         fit_rollouts: Optional[int] = typer.Option(None, min=1, help="--same-delay: rollouts per "
                                                    "condition to fit (default the run's fit_recent); "
                                                    "--sensitivity: refit on this many new ones."),
         per_t: Optional[str] = typer.Option(None, metavar="SEEDS", help="--same-delay: also print "
                                             "these seeds' (comma-separated) fits per timestep."),
         reach: bool = typer.Option(False, help="Print how far the plans and their nominals lie from "
                                                "the rollouts fitted, in the rollouts' spread, instead."),
         sensitivity: Optional[float] = typer.Option(None, min=1e-6, metavar="DELTA", help="Print the "
                                                     "models' d(final error)/d(u_t) against the rig's "
                                                     "(central differences of +-DELTA rad/s) instead."),
         open_loop: bool = typer.Option(False, help="--sensitivity or --replan, with --fit-rollouts: refit "
                                                    "on the nominal controls played open loop with the "
                                                    "run's noise."),
         replan: bool = typer.Option(False, help="With --fit-rollouts: run the next iteration's inner loop "
                                                 "on the run's fit and on the refit, and play both on the rig, "
                                                 "instead.")) -> None:
    """Print, per seed: policy and controllers on the rig, the model's prediction, and the
    model's one-step error on the rollouts it fitted and on the new ones."""
    script_start()  # the collector and the compilation cache, as pour.py's
    # a bad --refit or --probe fails before the checkpoint is restored (and the programs built):
    # its form before the run's config is read, its values against that config
    options = [(o, t) for o, t in (("--refit", refit), ("--probe", probe)) if t is not None]
    for option, text in options:
        field_values(text, option)
    seeds = per_t_seeds(per_t)
    refits = same_delay or replan or sensitivity is not None  # the options that refit on new rollouts
    if open_loop and not (fit_rollouts and (replan or sensitivity is not None)):
        raise typer.BadParameter("--open-loop goes with --fit-rollouts and --sensitivity or --replan",
                                 param_hint="'--open-loop'")
    if (seeds and not same_delay) or (fit_rollouts and not refits) or (replan and not fit_rollouts):
        raise typer.BadParameter("--per-t goes with --same-delay, --fit-rollouts with --same-delay, "
                                 "--sensitivity or --replan, and --replan needs --fit-rollouts",
                                 param_hint="'--fit-rollouts'")
    configs = load_configs(run_dir)
    parsed = {option: field_values(text, option, configs[:3]) for option, text in options}
    rig_cfg, task_cfg, gps_cfg, state, step = load(run_dir, step, configs)
    new = 1 + gps_cfg.samples_per_iteration + (0 if gps_cfg.sample_held else 1)
    if refit is not None:
        return print_refit(*parsed["--refit"], rig_cfg, task_cfg, gps_cfg, state, new, key_seed)
    if reach:
        return print_reach(gps_cfg, state, step, new)
    if replan:
        return print_replan(rig_cfg, task_cfg, gps_cfg, state, step, key_seed, draws, fit_rollouts, open_loop)
    if sensitivity is not None:
        return print_sensitivity(rig_cfg, task_cfg, gps_cfg, state, step, key_seed, sensitivity, fit_rollouts,
                                 open_loop)
    if initial:
        return print_initial(run_dir, rig_cfg, task_cfg, gps_cfg, state, step)
    if same_delay:
        return print_same_delay(rig_cfg, task_cfg, gps_cfg, state, step, key_seed,
                                fit_rollouts or gps_cfg.fit_recent, seeds)
    if probe is not None:
        return print_probe(*parsed["--probe"], rig_cfg, task_cfg, gps_cfg, state, step)
    rig, n, T = make_rig(rig_cfg, task_cfg), gps_cfg.history, task_cfg.horizon
    fills = jnp.asarray(task_cfg.fills)
    keys = jnp.swapaxes(draw_keys(key_seed, draws, len(task_cfg.fills)), 0, 1)  # [N, D, 2]
    new_count = new

    errs = lambda policy, f, ks: draw_errors(rig, n, policy, f, ks)

    @jax.jit
    def per_seed(st):
        pol = jax.vmap(lambda f, ks: errs(gps.rig_policy(st.params, n), f, ks))(fills, keys)
        ctl = jax.vmap(lambda c, f, ks: errs(controller_policy(c, n), f, ks))(st.controller, fills, keys)
        # the plan's controls, no feedback: what the model forecast
        ol = jax.vmap(lambda U, f, ks: errs(gps.open_loop_policy(U, n), f, ks))(st.trajectory.U, fills, keys)
        fitted_X, fitted_U = rollouts_before(st, gps_cfg.fit_recent, new_count)
        fresh_X, fresh_U = rollouts_before(st, new_count, 0)
        e_fit = jax.vmap(one_step_r_error)(st.dynamics, fitted_X, fitted_U)
        e_new = jax.vmap(one_step_r_error)(st.dynamics, fresh_X, fresh_U)
        sd = jnp.sqrt(jnp.mean(st.dynamics.Sigma[:, :, 1, 1], axis=1))
        return pol, ctl, ol, -st.trajectory.X[:, T, 1], e_fit, e_new, sd

    typer.echo(f"{run_dir}, iteration {step}, {draws} delay draws per condition; mean |error| (g)\n")
    typer.echo("| seed | held policy on the rig | its bias | its spread | controllers on the rig | their bias | "
               "their spread | the plans open loop on the rig | controllers, model's prediction | "
               "model's 1-step error on r: fitted rollouts | new rollouts | model's own sd |")
    typer.echo("|---:|" + "---:|" * 11)
    rows = []
    for s, st in seed_states(state):
        out = [np.asarray(a) for a in per_seed(st)]
        pol, ctl, ol, pred, e_fit, e_new, sd = out
        row = [np.abs(pol).mean(), *bias_spread(pol), np.abs(ctl).mean(), *bias_spread(ctl), np.abs(ol).mean(),
               np.abs(pred).mean(), np.sqrt(np.mean(e_fit**2)), np.sqrt(np.mean(e_new**2)),
               np.sqrt(np.mean(sd**2))]
        rows.append(row)
        typer.echo(f"| {s} | " + " | ".join(f"{v:.2f}" for v in row) + " |")
    m = np.mean(rows, axis=0)
    typer.echo("| **mean** | " + " | ".join(f"**{v:.2f}**" for v in m) + " |")


if __name__ == "__main__":
    app()
