"""The pouring task: its problem, its rig and its baselines, built once for every script.

    task = make_pouring(RigConfig(), TaskConfig(), GPSConfig())
    gps = make_gps(task.problem, gps_cfg)          # the learner, on the MJX rig
    task.rig, task.baselines["PID"]                # the rig and the baselines

The problem (``gpsjax.gps.Problem``): the pouring cost (``gpsjax.tasks.cost``) plus a
penalty on commands beyond the rig's limit, on the conditions ``task_cfg.fills``; the
PID as the initial controller; the 4-D observation ``[theta, r, dr, m]`` of
``gpsjax.rig.rig``; one command (the wrist's velocity, rad/s). A new cost term goes into
:func:`pouring_cost`; a second task is a second file like this one.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import jax
import jax.numpy as jnp

from gpsjax.config import PouringCost, RigConfig, TaskConfig
from gpsjax.dynamics import DynamicsConfig
from gpsjax.gps import GPSConfig, PolicyNetwork, Problem
from gpsjax.policy import PolicyFitConfig, network_of
from gpsjax.rig.rig import OBS_DIM, Rig, make_rig, rollout
from gpsjax.tasks.baselines import PID, OnsetPour
from gpsjax.tasks.cost import make_pouring_cost

DU = 1  # the wrist's velocity command (rad/s)
TOLERANCE_G = 10.0  # a pour within +-10 g of the target succeeds (the paper's)
COMMAND_PENALTY = 100.0  # per (rad/s)^2 beyond the command limit


def pouring_cost(task_cfg: TaskConfig, max_velocity: float) -> Callable:
    """l(x, u, t): the pouring cost of task_cfg.cost (gpsjax.tasks.cost) plus COMMAND_PENALTY
    ||relu(|u| - max_velocity)||^2 for t < T. A new cost term goes here."""
    T = task_cfg.horizon
    pour_cost = make_pouring_cost(task_cfg.cost, T)

    def cost(x, u, t):
        # the rig clips commands at +-max_velocity; without this the optimizer plans
        # with commands the wrist will not execute
        over = jax.nn.relu(jnp.abs(u) - max_velocity)
        return pour_cost(x, u, t) + jnp.where(t < T, COMMAND_PENALTY * jnp.sum(over**2), 0.0)

    return cost


def initial_pid(task_cfg: TaskConfig, max_velocity: float, noise_std: float = 0.0) -> PID:
    """The initial controller: PID at the task's rate, its commands limited to
    task_cfg.pid_max_velocity (None: the rig's max_velocity)."""
    limit = max_velocity if task_cfg.pid_max_velocity is None else min(task_cfg.pid_max_velocity, max_velocity)
    return PID(dt=task_cfg.dt, noise_std=noise_std, max_velocity=limit,
               noise_after_limit=task_cfg.pid_noise_after_limit)


def pouring_problem(task_cfg: TaskConfig, gps_cfg: GPSConfig, rollout_fn: Optional[Callable],
                    max_velocity: float = 1.0) -> Problem:
    """The pouring problem on rollout_fn(policy, carry0, fill, key) (the MJX rig's, a host
    rig's (None: collected on the host) or a stand-in's)."""
    pid = initial_pid(task_cfg, max_velocity)
    return Problem(cost=pouring_cost(task_cfg, max_velocity),
                   conditions=jnp.asarray(task_cfg.fills, jnp.float64), T=task_cfg.horizon, du=DU,
                   obs_dim=OBS_DIM, max_command=max_velocity,
                   initial_controller=lambda sd: dataclasses.replace(pid, noise_std=sd),
                   policy=PolicyNetwork(init=network_of(gps_cfg.network)), rollout=rollout_fn)


def baseline_controllers(rig_cfg: RigConfig, task_cfg: TaskConfig, noise_std: float = 0.0) -> dict:
    """The two baselines for a rig and task: {"PID": PID, "OnsetPour": OnsetPour}.

    PID (initial_pid, GPS's initial controller) runs on the delayed reading at the task's
    rate; OnsetPour knows this rig's cup.
    """
    return {"PID": initial_pid(task_cfg, rig_cfg.max_velocity, noise_std),
            "OnsetPour": OnsetPour.for_configs(rig_cfg, task_cfg, noise_std=noise_std)}


@dataclasses.dataclass(frozen=True, eq=False)
class Pouring:
    """The pouring task, built: the MJX rig, the problem on it, the baselines."""

    rig: Rig
    problem: Problem
    baselines: dict


def make_pouring(rig_cfg: RigConfig = RigConfig(), task_cfg: TaskConfig = TaskConfig(),
                 gps_cfg: GPSConfig = GPSConfig(), unroll: tuple[int, int] | None = None) -> Pouring:
    """The pouring task on the MJX rig of rig_cfg and task_cfg (unroll: make_rig's, the
    rig's loop unrolling, which changes the program and not the results)."""
    rig = make_rig(rig_cfg, task_cfg, unroll)
    problem = pouring_problem(task_cfg, gps_cfg, lambda p, c, f, k: rollout(rig, p, c, f, k),
                              rig_cfg.max_velocity)
    return Pouring(rig=rig, problem=problem, baselines=baseline_controllers(rig_cfg, task_cfg))


def tiny_configs() -> tuple[RigConfig, TaskConfig, GPSConfig]:
    """The tiny configuration of the tests and the notebooks' CI settings (T = 10, 3
    conditions, n = 2, 2 inner steps, short fits and EM): the one definition, so that they
    all compile the same programs (and share them through the compilation cache)."""
    # the full-speed initial PID and no flow price: in 5 s a slow tilt never reaches the
    # onset, and the tiny runs check the machinery, not the slow pour
    task = TaskConfig(horizon=10, num_conditions=3, fill_min_g=200.0, fill_max_g=400.0,
                      pid_max_velocity=None, cost=PouringCost(flow=0.0))
    gps = GPSConfig(
        history=2, inner_steps=2, initial_rollouts=2, samples_per_iteration=1, policy_rollouts=2, max_rollouts=8,
        eval_draws=2,
        policy_fit=PolicyFitConfig(num_steps=20, samples_per_point=5),
        dynamics=DynamicsConfig(em_iters=10, num_components=2, kmeans_iters=3),
    )
    return RigConfig(), task, gps


def overrides_of(cfg, default, prefix: str) -> list[str]:
    """The ``--set`` strings (``prefix.field=VALUE``, nested sections as dotted paths) that
    turn the config default into cfg."""
    import json

    out = []
    for f in dataclasses.fields(cfg):
        a, b = getattr(cfg, f.name), getattr(default, f.name)
        if dataclasses.is_dataclass(a):
            out += overrides_of(a, b, f"{prefix}.{f.name}")
        elif a != b:
            out.append(f"{prefix}.{f.name}={json.dumps(a)}")
    return out
