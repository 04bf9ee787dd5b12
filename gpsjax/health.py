"""The health check of one GPS iteration: which of its quantities are not finite.

``iteration_health`` runs inside the compiled iteration (``gpsjax.gps``) and adds to
its metrics:

- ``nonfinite``: [] int32, a bit mask over :data:`QUANTITIES` (bit i set: quantity i
  holds a NaN or an infinity); 0 when the iteration is healthy;
- ``dynamics_status``: [N] the dynamics fit's status (``gpsjax.dynamics.niw.STATUS_*``);
- ``policy_fit_status``: [] the worst status of the iteration's policy fits
  (``gpsjax.policy.fit.STATUS_*``).

The quantities, in the order the iteration computes them (so the first set bit names
where a NaN entered):

- ``rollouts``: the kept rollouts the dynamics are fitted to (valid slots only);
- ``dynamics``: the fitted F, f, Sigma, x0_mean, x0_cov;
- ``controller``: the last iLQG step's trajectory and controller (gains, covariances);
- ``policy_params``: the policy's parameters as the inner loop fitted them (before the
  accept/reject test);
- ``cost``: the new and the old policy's rollout costs;
- ``errors``: the reported errors of the held policy's noise-free rollouts.

The experiment (``gpsjax.experiment``) turns the mask into names (:func:`names`), stops
at the first unhealthy iteration unless told to keep going, and writes non-finite
numbers to results.json as null.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

QUANTITIES = ("rollouts", "dynamics", "controller", "policy_params", "cost", "errors")

# what each quantity is, for messages
DESCRIPTIONS = {
    "rollouts": "the rollouts the dynamics are fitted to (X, U)",
    "dynamics": "the dynamics fit (F, f, Sigma, x0)",
    "controller": "the iLQG controllers (trajectory, gains, covariances)",
    "policy_params": "the policy's parameters after the policy fit",
    "cost": "the rollout costs",
    "errors": "the evaluation rollouts' errors",
}


def all_finite(tree) -> jax.Array:
    """[] bool: every inexact leaf of tree is finite (integer and bool leaves are)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def nonfinite_mask(**quantities) -> jax.Array:
    """[] int32 bit mask: bit QUANTITIES.index(name) set where quantities[name] is not all finite."""
    mask = jnp.zeros((), jnp.int32)
    for name, tree in quantities.items():
        bit = 1 << QUANTITIES.index(name)
        mask = mask | jnp.where(all_finite(tree), 0, bit).astype(jnp.int32)
    return mask


def iteration_health(*, state, dynamics, trajectory, controller, params, fits, costs, errors) -> dict:
    """The health metrics of one iteration (see the module docstring).

    state: the GPSState the iteration started from (its kept rollouts: X, U, valid);
    dynamics: the fit; trajectory, controller: the last iLQG step's; params: the fitted
    policy; fits: the stacked policy-fit metrics (with "status"); costs: a tuple of cost
    arrays; errors: the reported errors.
    """
    valid = state.valid[..., None, None]
    data = (jnp.where(valid, state.X, 0.0), jnp.where(valid, state.U, 0.0))
    dyn = dynamics.replace(status=None) if getattr(dynamics, "status", None) is not None else dynamics
    out = {"nonfinite": nonfinite_mask(rollouts=data, dynamics=dyn,
                                       controller=(trajectory, controller), policy_params=params,
                                       cost=costs, errors=errors)}
    if getattr(dynamics, "status", None) is not None:
        out["dynamics_status"] = dynamics.status
    if "status" in fits:
        out["policy_fit_status"] = jnp.max(fits["status"])
    return out


def names(mask: int) -> list[str]:
    """The quantities whose bit is set in mask, in QUANTITIES' order."""
    return [q for i, q in enumerate(QUANTITIES) if int(mask) >> i & 1]
