"""The pouring task's baseline controllers on the delayed scale reading, in the rig's policy form.

A policy is `policy(carry, s: [4], t, key) -> (carry, u: [1])` (see
`gpsjax.rig.rig.rollout`); each baseline here is a frozen config with an
`init()` giving the carry and a `__call__` that is the policy.

- `PID`: the controller the paper initialized GPS with: PID on the grams
  remaining to the target, as the scale reports them (delayed), with optional
  Gaussian exploration noise on the command.
- `OnsetPour`: what a practitioner would write knowing the cup's geometry:
  tilt fast to just below the fill's onset angle, then tilt slowly while
  pouring, and rotate back early, once the reading plus the water estimated to
  be still in flight and on the scale's delay reaches the target.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.config import check_numbers
from gpsjax.rig import water


@dataclasses.dataclass(frozen=True)
class PID:
    """u = kp e + ki sum(e) dt + kd (e_t - e_{t-1}) / dt, e = grams remaining (delayed)."""

    kp: float = 0.004  # rad/s per gram
    ki: float = 0.0
    kd: float = 0.02
    dt: float = 0.5
    noise_std: float = 0.0  # rad/s, exploration noise added to every command
    max_velocity: float = 1.0  # rad/s, the limit of the command
    # the noise after the limit instead of before (the rig then clips to its own limit)
    noise_after_limit: bool = False

    def __post_init__(self):
        check_numbers(self, ("dt", "max_velocity"))
        # noise_std may be an array, traced (one PID per vmapped lane): checked when concrete
        if not isinstance(self.noise_std, jax.core.Tracer) and not np.all(np.asarray(self.noise_std) >= 0):
            raise ValueError(f"noise_std={self.noise_std!r}: must be non-negative")

    def init(self):
        return {"integral": jnp.zeros(()), "prev_e": jnp.full((), jnp.nan)}

    def __call__(self, carry, s, t, key):
        e = s[1]
        prev = jnp.where(jnp.isnan(carry["prev_e"]), e, carry["prev_e"])
        integral = carry["integral"] + e * self.dt
        u = self.kp * e + self.ki * integral + self.kd * (e - prev) / self.dt
        # Before the limit (the default), a PID that is saturated for most of the pour (the
        # slow tilt: 0.4 rad/s of command against TaskConfig.pid_max_velocity's 0.1) clips
        # its noise away: the initial rollouts then have the same commands for most of the
        # pour, and GPS's first fit cannot tell what the command does. After it, they
        # explore; RESULTS.md measures both (TaskConfig.pid_noise_after_limit).
        noise = self.noise_std * jax.random.normal(key, ())
        if self.noise_after_limit:
            u = jnp.clip(u, -self.max_velocity, self.max_velocity) + noise
        else:
            u = jnp.clip(u + noise, -self.max_velocity, self.max_velocity)
        return {"integral": integral, "prev_e": e}, jnp.reshape(u, (1,))


@dataclasses.dataclass(frozen=True)
class OnsetPour:
    """Tilt fast to the onset, pour slowly, rotate back early by the water still to come.

    The onset angle comes from the cup's known radius and height and the fill
    (the cup's grams at t = 0, s[3]); the water still to come is the reading's
    current rate times `lead_s` (the scale's lag plus the fall plus the time the
    flow needs to stop).
    """

    cup_radius_cm: float = 4.0
    cup_height_cm: float = 12.0
    target_g: float = 100.0
    margin_rad: float = 0.1  # stop the fast tilt this far below the onset
    pour_rate: float = 0.03  # rad/s while pouring
    lead_s: float = 1.0
    dt: float = 0.5
    max_velocity: float = 1.0
    noise_std: float = 0.0

    def init(self):
        return {"onset": jnp.full((), jnp.nan), "back": jnp.zeros((), bool)}

    def __call__(self, carry, s, t, key):
        angle, remaining, delta = s[0], s[1], s[2]
        onset = jnp.where(jnp.isnan(carry["onset"]),
                          water.onset_angle(s[3], self.cup_radius_cm, self.cup_height_cm),
                          carry["onset"])
        rate = jnp.maximum(-delta, 0.0) / self.dt  # grams per second reaching the scale
        back = carry["back"] | (remaining - rate * self.lead_s <= 0.0)
        approach = jnp.clip((onset - self.margin_rad - angle) / self.dt, self.pour_rate,
                            self.max_velocity)
        u = jnp.where(back, -self.max_velocity, approach)
        u = u + self.noise_std * jax.random.normal(key, ())
        u = jnp.clip(u, -self.max_velocity, self.max_velocity)
        return {"onset": onset, "back": back}, jnp.reshape(u, (1,))

    @classmethod
    def for_configs(cls, rig_cfg, task_cfg, **kw):
        return cls(cup_radius_cm=rig_cfg.cup_radius_cm, cup_height_cm=rig_cfg.cup_height_cm,
                   target_g=task_cfg.target_g, dt=task_cfg.dt,
                   max_velocity=rig_cfg.max_velocity, **kw)
