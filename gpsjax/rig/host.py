"""The pouring rig on the host: the wrist in MuJoCo's C library (the same MJCF as the MJX
rig), the same water and scale functions, stepped from Python one control step at a time.

The stand-in for a real robot: it implements the host rig protocol that
``gpsjax.gps.host`` drives (a real robot implements the same four methods)::

    reset(condition, key)   start a rollout: an upright cup holding `condition` grams
                            (key: the rig's own draws, the scale's delay and noise; a
                            robot ignores it)
    observe() -> s          the observation now, [obs_dim] (numpy)
    step(u)                 apply the command u: [du] for one control period (1 / rate_hz)
    error() -> float        after the last step: the rollout's reported error (true grams
                            poured minus the target; reported, never learned from)

Given the same keys as ``gpsjax.rig.rig.rollout`` it draws the same delay window and the
same scale noise, and its rollouts equal the MJX rig's to MuJoCo's agreement with MJX
(tests/test_host.py). The water and the scale are the jnp functions of water.py and
scale.py, jitted once per rig config and called once per physics step.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gpsjax.config import RigConfig, TaskConfig, check_compatible, samples_per_control
from gpsjax.rig import scale, water, wrist


@functools.lru_cache(maxsize=8)
def _jitted(cfg: RigConfig):
    """The rig's jnp pieces for the host loop, jitted once per config."""

    def after_physics(theta, cup_g, head, fall, bowl):
        """The water after one physics step at angle theta, and the load of the next one."""
        poured, h = water.outflow_and_head(theta, cup_g, cfg.physics_dt, cfg.cup_radius_cm, cfg.cup_height_cm,
                                           cfg.discharge_coeff, cfg.gravity_cm_s2, cfg.head_threshold_cm,
                                           guess=head)
        fall, landed = scale.fall_push(fall, poured)
        cup_g = cup_g - poured
        return cup_g, h, fall, bowl + landed, wrist.water_torque(theta, cup_g, cfg)

    def read(fir, window, key):
        k_read, key = jax.random.split(key)
        return scale.read(scale.fir_output(fir, window), k_read, cfg.scale_noise_g, cfg.scale_quantum_g), key

    def reset(fill, key):
        k_window, k_read, key = jax.random.split(key, 3)
        zero = jnp.zeros((), jnp.float64)
        reading = scale.read(zero, k_read, cfg.scale_noise_g, cfg.scale_quantum_g)
        window = scale.draw_window(k_window, cfg.window_min_samples, cfg.window_max_samples)
        return reading, window, key, wrist.water_torque(jnp.asarray(cfg.joint_min, jnp.float64), fill, cfg)

    return (jax.jit(after_physics), jax.jit(scale.fir_push), jax.jit(read), jax.jit(reset),
            jax.jit(lambda bowl, fall: bowl + jnp.sum(fall)))


class HostRig:
    """The pouring rig stepped from Python (see the module docstring for the protocol)."""

    obs_dim = 4

    def __init__(self, rig_cfg: RigConfig = RigConfig(), task_cfg: TaskConfig = TaskConfig()):
        check_compatible(rig_cfg, task_cfg)
        if rig_cfg.dtype != "float64":
            raise ValueError(f"RigConfig.dtype={rig_cfg.dtype!r}: the host rig runs MuJoCo's C library "
                             f"in float64; the float32 physics is the MJX rig's (gpsjax.rig.rig)")
        self.rig_cfg, self.task_cfg = rig_cfg, task_cfg
        self.model = wrist.mj_model(rig_cfg)
        # MJX's one CG iteration solves the hinge's limit exactly (wrist.SOLVER_ITERATIONS);
        # C MuJoCo's solver stops short of that in one, so it runs MuJoCo's defaults here
        # (Newton, 100 / 50 iterations)
        self.model.opt.iterations, self.model.opt.ls_iterations = 100, 50
        self.model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
        self.data = mujoco.MjData(self.model)
        self._samples = samples_per_control(rig_cfg, task_cfg)
        self._after, self._fir_push, self._read, self._reset, self._poured = _jitted(rig_cfg)

    def reset(self, fill, key) -> None:
        cfg = self.rig_cfg
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = cfg.joint_min
        self.fill = jnp.asarray(fill, jnp.float64)
        self.reading, self.window, self.key, self.torque = self._reset(self.fill, key)
        self.prev_reading = self.reading
        self.cup_g, self.head = self.fill, jnp.zeros((), jnp.float64)
        self.fall = jnp.zeros((cfg.fall_steps,), jnp.float64)
        self.bowl = jnp.zeros((), jnp.float64)
        self.fir = jnp.zeros((cfg.window_max_samples,), jnp.float64)

    def step(self, u) -> None:
        cfg = self.rig_cfg
        u = float(np.clip(np.reshape(np.asarray(u, np.float64), ()), -cfg.max_velocity, cfg.max_velocity))
        for _ in range(self._samples):
            for _ in range(cfg.substeps_per_sample):
                self.data.ctrl[0] = u
                self.data.qfrc_applied[0] = float(self.torque)
                mujoco.mj_step(self.model, self.data)
                self.cup_g, self.head, self.fall, self.bowl, self.torque = self._after(
                    self.data.qpos[0], self.cup_g, self.head, self.fall, self.bowl)
            self.fir = self._fir_push(self.fir, self.bowl)
        self.prev_reading = self.reading
        self.reading, self.key = self._read(self.fir, self.window, self.key)

    def observe(self) -> np.ndarray:
        r, prev = float(self.reading), float(self.prev_reading)
        return np.array([self.data.qpos[0], self.task_cfg.target_g - r, prev - r, float(self.fill) - r])

    def poured(self) -> float:
        """True grams poured (bowl + in flight)."""
        return float(self._poured(self.bowl, self.fall))

    def error(self) -> float:
        return self.poured() - self.task_cfg.target_g
