"""Per-seed metrics of GPS's first iterations: what the inner loop did under the first fits.

    python experiments/first_iteration.py --seeds 10 --set gps.history=2 \
        --set rig.scale_window_min_s=1 --set rig.scale_window_max_s=2

Builds the programs of `pour.py --seeds K` for the default configs with the `--set`
overrides (pour.py's syntax: rig., task. or gps. fields), runs init and `--iterations`
iterations from `--seed`, and prints per iteration and seed the inner loop's diagnostics,
each the maximum over the conditions: iLQG's cost before the first and after the last
inner step (under the model), the step's KL, the predicted improvement, the policy fit's
loss, and whether the step was kept, without a run folder (a run's results.json has them
per seed in diagnostics_per_seed, but not the maximum over the conditions). A first fit that cannot identify the command shows as
costs and KLs many orders above the others.

--model adds, per condition, what the iteration's fitted model (state.dynamics: F = [Fx Fu])
and iLQG's gains K say about stability: log10 of |prod_t Fx_t| (the model's open-loop growth
over the horizon) and of |prod_t (Fx_t + Fu_t K_t)| (the closed loop under the new gains), the
largest spectral radius of Fx_t, max |K| and max |Fu| (RESULTS.md, "The first iteration's
divergence"), and the fraction of the commands' variance that is linear in the states in the
data the iteration fits from (R^2 of u on [x, 1] over the condition's rollouts in the buffer and
times: 1 where the data are closed-loop without noise, the commands a linear function of the
state, so a fit cannot tell Fx from Fu).
"""

from __future__ import annotations

from typing import List

import jax
import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax import experiment as ex
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.gps import GPSConfig
from gpsjax.experiment.cli import script_start

app = typer.Typer(add_completion=False)
COLUMNS = ("ilqg_cost_before", "ilqg_cost_after", "kl", "predicted_improvement", "policy_loss")
MODEL_COLUMNS = ("log10_open_growth", "max_rho_Fx", "log10_closed_growth", "max_abs_K", "max_abs_Fu")


def command_r2(X: np.ndarray, U: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """R^2 of the least-squares fit of u on [x, 1] over each condition's valid rollouts and
    times. X: [..., M, T+1, dx], U: [..., M, T, du], valid: [..., M] -> [...]."""
    out = np.empty(valid.shape[:-1])
    for i in np.ndindex(*out.shape):
        x = X[i][valid[i], :-1].reshape(-1, X.shape[-1])
        u = U[i][valid[i]].reshape(-1, U.shape[-1])
        A = np.c_[x, np.ones(len(x))]
        res = u - A @ np.linalg.lstsq(A, u, rcond=None)[0]
        out[i] = 1.0 - np.sum(res ** 2) / np.sum((u - u.mean(0)) ** 2)
    return out


def growth(A: np.ndarray) -> tuple[float, float]:
    """A: [T, d, d] -> (log10 of the spectral norm of A_{T-1} ... A_0, max_t spectral radius of A_t)."""
    P = np.eye(A.shape[-1])
    for a in A:
        P = a @ P
    return float(np.log10(np.linalg.norm(P, 2) + 1e-300)), float(np.max(np.abs(np.linalg.eigvals(A))))


def model_rows(F: np.ndarray, K: np.ndarray) -> np.ndarray:
    """F: [..., T, dx, dx + du] the fitted dynamics, K: [..., T, du, dx] the gains ->
    [..., len(MODEL_COLUMNS)]."""
    dx = F.shape[-2]
    Fx, Fu = F[..., :dx], F[..., dx:]
    lead = F.shape[:-3]
    out = np.empty(lead + (len(MODEL_COLUMNS),))
    for i in np.ndindex(*lead):
        g_open, rho = growth(Fx[i])
        g_closed, _ = growth(Fx[i] + Fu[i] @ K[i])
        out[i] = (g_open, rho, g_closed, np.max(np.abs(K[i])), np.max(np.abs(Fu[i])))
    return out


def seed_rows(metrics: dict) -> np.ndarray:
    """[K, len(COLUMNS) + 1] of one iteration's metrics (arrays [K, N] or [K]): each column's
    maximum over the conditions, then accepted as 0/1."""
    cols = [np.max(np.abs(np.asarray(metrics[c])).reshape(np.shape(metrics[c])[0], -1), axis=1)
            for c in COLUMNS]
    return np.stack(cols + [np.asarray(metrics["accepted"], np.float64)], axis=1)


def condition_rows(metrics: dict) -> np.ndarray:
    """[K, N, len(COLUMNS) + 1]: each column per seed and condition (a per-seed value, as the
    policy fit's loss, repeated over the conditions), then accepted as 0/1."""
    K, N = np.shape(metrics["ilqg_cost_before"])[:2]
    per = lambda a: np.broadcast_to(np.asarray(a, np.float64).reshape(K, -1), (K, N))
    return np.stack([per(metrics[c]) for c in COLUMNS] + [per(metrics["accepted"])], axis=2)


@app.command()
def main(seeds: int = typer.Option(10, min=1, help="Seeds, vmapped."),
         seed: int = typer.Option(0, min=0, help="First seed."),
         iterations: int = typer.Option(1, min=1, help="Iterations to run."),
         set_: List[str] = typer.Option([], "--set", help="SECTION.FIELD=VALUE, as pour.py's."),
         per_condition: bool = typer.Option(False, "--per-condition",
                                            help="A row per condition, not the maximum over them."),
         model: bool = typer.Option(False, "--model", help="Per condition, the fitted model's and the new "
                                    "gains' stability (implies --per-condition).")) -> None:
    script_start()  # the collector and the compilation cache, as pour.py's
    per_condition = per_condition or model
    rig_cfg, task_cfg, gps_cfg = ex.apply_overrides(RigConfig(), TaskConfig(), GPSConfig(), set_)
    progs = ex.build_programs(rig_cfg, task_cfg, gps_cfg, seeds)
    state = progs.init(ex.seed_keys(seed, seeds))
    what = "per condition" if per_condition else "max over conditions of |value|"
    typer.echo(f"first iterations, {seeds} seeds from {seed}, --set {' '.join(set_) or '(none)'}; {what}\n")
    head = "| iteration | seed | " + ("condition | " if per_condition else "")
    extra = MODEL_COLUMNS + ("data_r2_u_on_x",) if model else ()
    typer.echo(head + " | ".join(COLUMNS) + " | kept |" + "".join(f" {c} |" for c in extra) + "\n|"
               + "---:|" * (len(COLUMNS) + 3 + per_condition + len(extra)))
    for i in range(iterations):
        r2 = command_r2(*(np.asarray(a) for a in (state.X, state.U, state.valid))) if model else None
        state, m = progs.iteration(state)
        m = jax.device_get(m)
        rows = condition_rows(m) if per_condition else seed_rows(m)[:, None]
        stab = (np.concatenate([model_rows(np.asarray(state.dynamics.F), np.asarray(state.controller.K)),
                                r2[..., None]], -1) if model else None)
        for k, per_seed in enumerate(rows):
            for c, row in enumerate(per_seed):
                vals = " | ".join(f"{v:.3g}" for v in row[:-1])
                cond = f"{c} | " if per_condition else ""
                more = "".join(f" {v:.3g} |" for v in stab[k, c]) if model else ""
                typer.echo(f"| {i + 1} | {seed + k} | {cond}{vals} | {'yes' if row[-1] else 'no'} |{more}")


if __name__ == "__main__":
    app()
