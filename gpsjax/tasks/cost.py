r"""The pouring task's cost ``l(x, u, t)``; its weights are ``TaskConfig.cost``
(:class:`gpsjax.config.PouringCost`).

The pouring cost (the paper gives none)
---------------------------------------
The augmented state is ``x = [s_t, s_{t-1}, ...]``, newest first, with the rig
state ``s = [theta, r, dr, m]``: wrist angle (rad; 0 upright), grams remaining
to the target (target - scale reading; 100 at the start, 0 is the goal),
its change since the last step (g; negative while pouring) and grams in the
cup. Only the current state ``x[0:4]`` enters the cost: the older copies are
there for the dynamics and the policy to see through the scale's delay, and
they hold no information the cost should reward beyond what ``s_t`` holds.

``l(x, u, t)`` for t < T::

    running_l2 * r^2                                   keep pouring toward the target
  + flow * dr^2                                        pour slowly
  + action * |u|^2                                     smooth wrist motion
  + angle_limit * (relu(-theta)^2 + relu(theta - angle_max)^2)
  + w_t * (upright * theta^2 + settle * dr^2)          end window: back upright, flow stopped

and at t == T::

    final_l2 * r^2 + final_l1 * (sqrt(r^2 + final_l1_alpha^2) - final_l1_alpha)
  + upright * theta^2 + settle * dr^2
  + angle_limit * (...)

with the end-window ramp ``w_t = clip((t - (T - end_steps)) / end_steps, 0, 1)``.

Why these terms and weights (defaults in :class:`PouringCost`):

* The task is judged by the final error only, so the terminal term dominates.
  Quadratic (1/g^2) plus a pseudo-Huber term (10/g, smooth within ~2 g): the
  quadratic part alone has no pull left near 0 g, the L1-like part keeps a
  gradient of about 10 per gram there. A 10 g error costs ~182, a 5 g error
  ~59, a 1 g error ~3.4.
* The running term on r is small (1e-4/g^2: 1 per step at the full 100 g): it
  only breaks the tie between pouring early and late in favour of early, so the
  delayed scale has settled by T. A whole 50-step pour with typical running
  terms stays around 10-20, well under the cost of a 10 g error.
* The delayed scale means that the reading at T is stale while water is still
  falling or the cup is still tipped. Over the last ``end_steps`` steps
  (3 s at 2 Hz, longer than the 0.5-1 s delay plus the fall) and at T the cost
  asks for the cup upright (1/rad^2: ~1 per step at a pouring angle of 1 rad)
  and no flow (0.1/(g/step)^2: 10 at 10 g/step), so the pour ends before the
  horizon and the final reading is a settled one.
* ``flow`` (0.1/(g/step)^2, the end window's ``settle``) prices the flow itself
  while pouring. iLQG on a linear-Gaussian model is certainty-equivalent: it
  treats the scale's delay as known, so with ``flow = 0`` nothing stops it from
  pouring as fast as the wrist turns, and the learned policies did (about
  100 g/s at the peak, the whole 100 g in 4 s, against the onset pour's 10 g/s).
  Under a delay that varies from rollout to rollout by about a step, an error of
  about the flow per step is then left to chance; ``flow * dr^2`` makes slow flow
  cheaper than fast flow for the same grams. With it, GPS starts from a PID
  whose tilt is limited (``TaskConfig.pid_max_velocity``), so that the data begin
  in a slow pour (RESULTS.md measures both).
* The action penalty (0.1 (rad/s)^-2, so at most ~0.1 per step for |u| <= 1)
  keeps the wrist speed small where nothing else matters.
* Angles outside [0, angle_max] (the joint limits) are penalized (10/rad^2,
  one-sided quadratic): a fitted linear model extrapolates freely there and the
  optimizer must not exploit it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gpsjax.config import PouringCost
from gpsjax.control.cost import Cost, _check_horizon

RIG_STATE_DIM = 4  # s = [theta, r, dr, m]: gpsjax.rig.rig.OBS_DIM


def make_pouring_cost(params: PouringCost, T: int) -> Cost:
    """The pouring cost l(x: [dx], u: [du], t) -> scalar for horizon T (dx = 4 n)."""
    if not isinstance(params, PouringCost):
        raise ValueError(f"make_pouring_cost wants a PouringCost, got {type(params).__name__}")
    T = _check_horizon(T)
    p = params
    if p.end_steps > T:
        raise ValueError(f"PouringCost.end_steps = {p.end_steps} exceeds the horizon T = {T}")

    def l(x, u, t):
        if x.ndim != 1 or x.shape[0] < RIG_STATE_DIM or x.shape[0] % RIG_STATE_DIM:
            raise ValueError(f"pouring cost wants x: [4 n] (augmented rig state), got shape {x.shape}")
        if u.ndim != 1:
            raise ValueError(f"pouring cost wants u: [du], got shape {u.shape}")
        theta, r, dr = x[0], x[1], x[2]
        t = jnp.asarray(t)
        terminal = t == T
        limit = p.angle_limit * (jax.nn.relu(-theta) ** 2 + jax.nn.relu(theta - p.angle_max) ** 2)
        if p.end_steps > 0:
            w = jnp.clip((t - (T - p.end_steps)) / p.end_steps, 0.0, 1.0)
        else:
            w = jnp.where(terminal, 1.0, 0.0)
        end = w * (p.upright * theta**2 + p.settle * dr**2)
        final = p.final_l2 * r**2 + p.final_l1 * (jnp.sqrt(r**2 + p.final_l1_alpha**2) - p.final_l1_alpha)
        running = p.running_l2 * r**2 + p.flow * dr**2 + p.action * jnp.sum(u**2)
        return limit + end + jnp.where(terminal, final, running)

    l.T = T
    return l
