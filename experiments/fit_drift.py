"""Does the policy fit stand still when nothing asks it to move? From a run's checkpoint, per
seed: the held policy refitted onto its own commands at the buffer's states, warm-started from
its parameters and optimizer state as the inner loop is (inner_steps fits of
policy_fit.num_steps steps), and the RMS change of its command there after the first fit and
after the last, against the exploration noise.

    python experiments/fit_drift.py RUN [--step N]

A fit whose own noise moved the policy by about explore_std would make every small step a
coin flip (RESULTS.md, the sample step's section).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import typer

import gpsjax  # noqa: F401  (float64)
from gpsjax.policy import policy_apply, regress_policy


def drift(params, opt_state, X, valid, key, cfg):
    """One seed: X [N, M, T+1, dx], valid [N, M] -> [inner_steps] the RMS change of the command
    over the valid rollouts' states after each warm-started fit onto the policy's own commands."""
    x = X[:, :, :-1].reshape(-1, X.shape[-1])
    w = jnp.repeat(valid.reshape(-1), X.shape[2] - 1).astype(x.dtype)
    u = policy_apply(params, x)
    W = w[:, None, None] * jnp.eye(u.shape[-1])
    out = []
    for i in range(cfg.inner_steps):
        params, opt_state, _ = regress_policy(params, opt_state, x, u, jax.random.fold_in(key, i),
                                              cfg.policy_fit, W)
        d = policy_apply(params, x) - u
        out.append(jnp.sqrt(jnp.sum(w[:, None] * d**2) / (jnp.sum(w) * u.shape[-1])))
    return jnp.stack(out)


def main(run: Path = typer.Argument(..., help="a pour.py run folder with checkpoints/"),
         step: Optional[int] = typer.Option(None, help="the checkpoint (default: the last)")):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from diagnose import load

    _, _, cfg, state, step = load(run, step)
    K = state.count.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(0), K)
    r = np.asarray(jax.jit(jax.vmap(lambda *s: drift(*s, cfg)))(state.params, state.opt_state, state.X,
                                                                 state.valid, keys))
    print(f"{run}, checkpoint {step}: the RMS change of the command (rad/s) at the buffer's states "
          f"when the policy is refitted onto its own commands (explore_std = {cfg.explore_std})\n")
    print(f"| seed | after fit 1 | after fit {cfg.inner_steps} |\n|---:|---:|---:|")
    for k in range(K):
        print(f"| {k} | {r[k, 0]:.4f} | {r[k, -1]:.4f} |")
    print(f"| largest | {r[:, 0].max():.4f} | {r[:, -1].max():.4f} |")


if __name__ == "__main__":
    typer.run(main)
