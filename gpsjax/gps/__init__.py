"""Guided policy search with delayed sensing, written against a :class:`Problem`.

One iteration (the paper's section 3.2), for all conditions at once, as three pure
functions:

1. improve (``improve.py``): fit the time-varying linear-Gaussian dynamics of every
   condition from its rollouts so far (NIW posterior per timestep, GMM prior); then
   ``inner_steps`` times one iLQG step on every condition with the cost
   ``l(x, u) + lam ||u - pi(x)||^2 + eta_c ||u - pi_old(x)||^2`` (pi_old: the policy
   that collected the data; eta_c a per-condition trust region) and one fit of the
   policy pi to all conditions' controllers, at their trajectory points and at the
   states the newest rollouts visited;
2. collect (``collect.py``): roll the new policy out from every condition's start (one
   noise-free rollout and ``samples_per_iteration`` with exploration noise, and on the
   fixed eval draws) and the old one noise-free under the same rig keys;
3. the step rule (``step_rule.py``): keep the new policy only if its summed cost is not
   higher (``reject_worse``), adapt eta_c (or the KL rule's step), add the rollouts to
   the data.

``make_gps(problem, config)`` binds them (``core.py``): ``jax.jit(iteration)`` is the one
compiled program per GPS iteration on a simulator, ``jax.vmap`` runs many seeds; for a
robot, ``gpsjax.gps.host`` collects on the host. The problem (``problem.py``) is all the
learner knows of the task: ``gpsjax.tasks.pouring`` builds the pouring one.
"""

from gpsjax.gps.collect import collect, evaluate
from gpsjax.gps.config import ABSENT_FIELDS, STEP_RULES, GPSConfig
from gpsjax.gps.core import GPSFunctions, init, iteration, iteration_keys, make_gps
from gpsjax.gps.improve import (Improvement, controller_training_points, fit_dynamics,
                                fit_local_dynamics, fit_policy_step, improve, inner_loop)
from gpsjax.gps.problem import (PolicyNetwork, Problem, history_policy, open_loop_policy, policy_carry, rig_policy,
                                rollout_cost)
from gpsjax.gps.sample_step import cost_to_go, held_rollouts, pi2_change, pi2_weights, sample_step, uses_sample_step
from gpsjax.gps.state import GPSState, fit_window, insert_rollouts, newest_rollouts, recent_mask
from gpsjax.gps.step_rule import accepts, adjust_step, rolls_out_held, step_rule

__all__ = [
    "ABSENT_FIELDS", "GPSConfig", "GPSFunctions", "GPSState", "Improvement", "PolicyNetwork", "Problem",
    "STEP_RULES",
    "accepts", "adjust_step", "collect", "controller_training_points", "evaluate", "fit_dynamics",
    "fit_local_dynamics", "fit_policy_step", "history_policy", "improve", "init", "insert_rollouts", "open_loop_policy",
    "fit_window", "inner_loop", "iteration", "iteration_keys", "make_gps", "newest_rollouts", "policy_carry",
    "recent_mask", "cost_to_go", "held_rollouts", "pi2_change", "pi2_weights", "sample_step", "uses_sample_step",
    "rig_policy", "rolls_out_held", "rollout_cost", "step_rule",
]
