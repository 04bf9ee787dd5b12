"""GPSState, what one seed's run carries between iterations, and its rollout buffer."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from gpsjax.control.controller import LinearGaussianController, Trajectory
from gpsjax.dynamics import GMM, LinearGaussianDynamics


@struct.dataclass
class GPSState:
    """Everything one seed's GPS run carries between iterations (N conditions, M = max_rollouts).

    X: [N, M, T+1, dx] augmented states and U: [N, M, T, du] controls of the rollouts
    kept; valid: [N, M] which slots hold one; count: rollouts written per condition
    (the next goes to slot count % M). nominal: the last evaluation rollouts
    (X [N, T+1, dx], U [N, T, du]), where iLQG starts. dynamics, trajectory,
    controller: the last fit and iLQG result, with a leading [N]. lam: [N] the
    policy term's weights and eta: [N] the trust-region weights (both traced, so a
    sweep over them is one program); step_mult: [N] the KL rule's step multipliers;
    held_cost: [N] the held policy's mean cost over the eval draws (0 before the first
    iteration) and held_eval_errors: [N, D] its errors there (NaN until an iteration keeps
    a policy: the initial one is not evaluated); held_since: [N] the count at which the held
    policy's first rollout was written (with sample_held, the rollouts written since are all
    its own: GPSConfig.fit_held); held_by_sample: [] whether the held policy was kept as a
    sample-based step (GPSConfig.sample_step_after); eval_key: the key of the run's fixed eval
    draws. params, opt_state: the policy and its optimizer.
    key; iteration.
    """

    X: jax.Array
    U: jax.Array
    valid: jax.Array
    count: jax.Array
    nominal: Trajectory
    dynamics: LinearGaussianDynamics
    prior: GMM
    trajectory: Trajectory
    controller: LinearGaussianController
    lam: jax.Array
    eta: jax.Array
    step_mult: jax.Array
    held_cost: jax.Array
    held_eval_errors: jax.Array
    held_since: jax.Array
    held_by_sample: jax.Array
    eval_key: jax.Array
    params: Any  # the policy network's parameters (PolicyParams by default)
    opt_state: Any
    key: jax.Array
    iteration: jax.Array


# Fields a newer GPSState has and an older checkpoint lacks: each one's value from the
# restored older fields, as the older code behaved (gpsjax.experiment's restore fills them).
ADDED_FIELDS = {
    # 2026-12-17, for fit_held: the older code's window never looked back (fit_recent)
    "held_since": lambda fields: fields["count"],
    # 2026-12-18, for sample_step_after: no older policy was a sample step's
    "held_by_sample": lambda fields: jnp.zeros_like(fields["iteration"], bool),
}


def upgrade_fields(fields: dict) -> GPSState:
    """A GPSState from the top-level fields of an older checkpoint (a dict by field name),
    the fields it lacks filled in by ADDED_FIELDS; ValueError naming any other that lacks."""
    missing = [f for f in GPSState.__dataclass_fields__ if f not in fields]
    unknown = [f for f in missing if f not in ADDED_FIELDS]
    if unknown:
        raise ValueError(f"the checkpoint's state lacks the fields {unknown}, which no upgrade fills")
    return GPSState(**fields, **{f: ADDED_FIELDS[f](fields) for f in missing})


def has_eval_cost(state: GPSState):
    """[] bool: whether the held policy has been measured on the eval draws (an iteration kept
    it; the initial policy has not been)."""
    return jnp.all(jnp.isfinite(state.held_eval_errors))


def insert_rollouts(state_X, state_U, valid, count, X_new, U_new):
    """Write rollouts X_new: [N, S, T+1, dx], U_new: [N, S, T, du] into the ring buffer."""
    M = state_X.shape[1]
    S = X_new.shape[1]
    slots = (count[:, None] + jnp.arange(S)[None, :]) % M  # [N, S]
    rows = jnp.arange(state_X.shape[0])[:, None]
    return (state_X.at[rows, slots].set(X_new), state_U.at[rows, slots].set(U_new),
            valid.at[rows, slots].set(True), count + S)


def recent_mask(valid, count, recent):
    """valid: [N, M], count: [N], recent: int or [N] -> [N, M]: the slots of the `recent`
    newest rollouts."""
    M = valid.shape[1]
    age = (count[:, None] - 1 - jnp.arange(M)[None, :]) % M  # 0 = newest
    return valid & (age < jnp.reshape(recent, (-1, 1)))


def fit_window(config, count, held_since):
    """count, held_since: [N] -> [N]: how many newest rollouts the NIW fits use: fit_recent,
    or with fit_held > fit_recent all of the held policy's own (count - held_since), at
    least fit_recent and at most fit_held."""
    if config.fit_held <= config.fit_recent:
        return jnp.full_like(count, config.fit_recent)
    return jnp.clip(count - held_since, config.fit_recent, config.fit_held)


def newest_rollouts(X, count, R: int):
    """X: [N, M, ...], count: [N] -> [N, R, ...]: each condition's R newest rollouts."""
    M = X.shape[1]
    slots = (count[:, None] - 1 - jnp.arange(R)[None, :]) % M  # [N, R]
    return X[jnp.arange(X.shape[0])[:, None], slots]

