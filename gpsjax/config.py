"""Frozen, validated configuration of the rig and the task.

Every physical parameter of the simulated rig lives in `RigConfig`; the
pouring task's (horizon, rate, conditions, target, the cost's weights) in
`TaskConfig` and its `PouringCost`. The algorithm's settings, the history length n
among them, are `gpsjax.gps.GPSConfig`. Both refuse impossible values with a `ValueError` that names
the field and the value, so a typo on the command line fails before anything
is compiled or written.

Units: water in grams (density 1 g/cm^3, so grams == cm^3), lengths of the
cup in cm, the wrist in SI (rad, rad/s, N m), time in seconds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


def _check(cond: bool, name: str, value, why: str) -> None:
    if not cond:
        raise ValueError(f"{name}={value!r}: {why}")


def check_ints(cfg, names, lo: int = 1) -> None:
    """Every field in names of cfg is an integer >= lo (ValueError naming field and value)."""
    for name in names:
        v = getattr(cfg, name)
        _check(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo,
               name, v, f"must be an integer >= {lo}")


def check_numbers(cfg, names, positive: bool = True, upper: float | None = None) -> None:
    """Every field in names of cfg is a finite number, > 0 (positive) or >= 0, and at
    most upper when given."""
    for name in names:
        v = getattr(cfg, name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        _check(ok and (v > 0 if positive else v >= 0), name, v,
               "must be a finite positive number" if positive else "must be a finite non-negative number")
        if upper is not None:
            _check(v <= upper, name, v, f"must be at most {upper:g} (physical bounds)")


def check_bools(cfg, names) -> None:
    """Every field in names of cfg is a bool (not 0/1, not a string)."""
    for name in names:
        v = getattr(cfg, name)
        _check(isinstance(v, (bool, np.bool_)), name, v, "must be true or false")


def check_choice(cfg, name: str, choices) -> None:
    """The field name of cfg is one of choices."""
    v = getattr(cfg, name)
    _check(isinstance(v, str) and v in choices, name, v, f"must be one of {tuple(choices)}")


def check_optional_ints(cfg, names, lo: int = 1) -> None:
    """Every field in names of cfg is None or an integer >= lo."""
    check_ints(cfg, [n for n in names if getattr(cfg, n) is not None], lo)


def from_json(cls, d: dict):
    """The config cls from its JSON form (dataclasses.asdict's), nested sections built as
    their field's class (their defaults' types); validated as any construction."""
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        default = f.default if f.default is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(default) and isinstance(v, dict):
            v = from_json(type(default), v)
        elif isinstance(default, tuple) and isinstance(v, list):
            v = tuple(v)
        kw[f.name] = v
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {', '.join(sorted(unknown))}")
    return cls(**kw)


def check_instances(cfg, **classes) -> None:
    """Every field name=cls of cfg is a cls (a config section, not a number or string)."""
    for name, cls in classes.items():
        v = getattr(cfg, name)
        _check(isinstance(v, cls), name, v, f"must be a {cls.__name__}")


# Upper bounds of the rig's physical parameters: far beyond any tabletop pouring rig,
# but finite, so that a typo (1e200) fails here rather than as inf/NaN after the compile.
RIG_BOUNDS = {
    "cup_radius_cm": 100.0, "cup_height_cm": 200.0, "discharge_coeff": None,
    "gravity_cm_s2": 1e4, "head_threshold_cm": 100.0, "drop_height_cm": 1000.0,
    "cup_mass_kg": 100.0, "armature": 1e3, "actuator_kv": 1e4, "torque_limit": 1e4,
    "max_velocity": 100.0, "physics_dt": None, "scale_rate_hz": 1e4,
    "scale_window_min_s": 60.0, "scale_window_max_s": 60.0, "scale_quantum_g": 1e3,
    "scale_noise_g": 1e3,
}
RIG_DTYPES = ("float64", "float32")
NON_NEGATIVE = ("head_threshold_cm", "drop_height_cm", "scale_noise_g")


def _is_multiple(a: float, b: float) -> bool:
    """True when a / b is (numerically) a positive integer."""
    r = a / b
    return r >= 1 - 1e-9 and abs(r - round(r)) < 1e-6


@dataclasses.dataclass(frozen=True)
class RigConfig:
    """The simulated pouring rig (DESIGN.md section 2)."""

    # Cup and water (cm, g, s).
    cup_radius_cm: float = 4.0
    cup_height_cm: float = 12.0
    discharge_coeff: float = 0.6  # C_d of the weir over the lip
    gravity_cm_s2: float = 981.0
    head_threshold_cm: float = 0.0  # surface tension: head below this does not flow
    drop_height_cm: float = 25.0  # lip to bowl; the stream's fall time is sqrt(2 d / g)
    # Wrist (SI). The hinge is at the cup's mid-height on its axis.
    cup_mass_kg: float = 0.2
    armature: float = 0.25  # reflected motor and gripper inertia, kg m^2: a 50 ms lag at kv = 5
    actuator_kv: float = 5.0  # velocity-actuator gain, N m s / rad
    torque_limit: float = 2.0  # N m
    max_velocity: float = 1.0  # commands are clipped to +-max_velocity, rad/s
    joint_min: float = 0.0
    joint_max: float = math.pi
    physics_dt: float = 0.01  # s
    # Scale.
    scale_rate_hz: float = 20.0  # internal sampling of the bowl's mass
    scale_window_min_s: float = 0.5  # moving-average window, drawn per rollout
    scale_window_max_s: float = 1.0
    scale_quantum_g: float = 0.1
    scale_noise_g: float = 0.2
    # The physics' precision: "float64" (the default), or "float32" for many-seed studies on a
    # GPU, where the physics is bound by memory bandwidth (gpsjax.rig.rig, RIG_DTYPES). The
    # observations and the grams poured come out in float64 either way.
    dtype: str = "float64"

    def __post_init__(self):
        check_choice(self, "dtype", RIG_DTYPES)
        for name, top in RIG_BOUNDS.items():
            check_numbers(self, (name,), positive=name not in NON_NEGATIVE, upper=top)
        check_numbers(self, ("joint_min", "joint_max"), positive=False)
        _check(self.physics_dt >= 1e-4, "physics_dt", self.physics_dt,
               "physics steps below 0.1 ms would take millions of steps per rollout")
        _check(self.discharge_coeff <= 1.0, "discharge_coeff", self.discharge_coeff,
               "a discharge coefficient above 1 is unphysical")
        _check(0.0 <= self.joint_min < self.joint_max <= math.pi + 1e-9, "joint_max",
               (self.joint_min, self.joint_max), "joint limits must satisfy 0 <= min < max <= pi")
        _check(self.scale_window_min_s <= self.scale_window_max_s, "scale_window_min_s",
               self.scale_window_min_s, f"must not exceed scale_window_max_s={self.scale_window_max_s}")
        _check(self.physics_dt <= 0.05, "physics_dt", self.physics_dt,
               "physics steps above 50 ms are too coarse for the wrist and the outflow")
        period = 1.0 / self.scale_rate_hz
        _check(_is_multiple(period, self.physics_dt), "scale_rate_hz", self.scale_rate_hz,
               f"the scale's sample period must be a whole number of physics steps "
               f"(physics_dt={self.physics_dt})")
        _check(self.scale_window_min_s >= period - 1e-12, "scale_window_min_s",
               self.scale_window_min_s,
               f"the delay window is shorter than one internal scale sample ({period} s)")

    # Derived sizes (Python ints: they shape arrays).
    @property
    def capacity_g(self) -> float:
        return math.pi * self.cup_radius_cm**2 * self.cup_height_cm

    @property
    def substeps_per_sample(self) -> int:
        return int(round(1.0 / (self.scale_rate_hz * self.physics_dt)))

    @property
    def fall_steps(self) -> int:
        """Length of the stream's delay line in physics steps (at least one)."""
        t_fall = math.sqrt(2.0 * self.drop_height_cm / self.gravity_cm_s2)
        return max(1, int(round(t_fall / self.physics_dt)))

    @property
    def window_min_samples(self) -> int:
        return max(1, int(round(self.scale_window_min_s * self.scale_rate_hz)))

    @property
    def window_max_samples(self) -> int:
        return max(1, int(round(self.scale_window_max_s * self.scale_rate_hz)))


@dataclasses.dataclass(frozen=True)
class PouringCost:
    """Weights of the pouring cost (gpsjax.tasks.cost, whose docstring gives the reasoning).

    Units: grams (g), radians, rad/s; steps are control steps.
    """

    final_l2: float = 1.0  # 1/g^2 on grams remaining at T
    final_l1: float = 10.0  # 1/g, pseudo-Huber on grams remaining at T
    final_l1_alpha: float = 2.0  # g, where the pseudo-Huber term turns from quadratic to linear
    running_l2: float = 1e-4  # 1/g^2 per step on grams remaining
    upright: float = 1.0  # 1/rad^2 per step on the angle, end window and T
    settle: float = 0.1  # 1/(g/step)^2 on the change of grams remaining, end window and T
    end_steps: int = 6  # steps of the end window before T (0: terminal step only)
    flow: float = 0.1  # 1/(g/step)^2 per step t < T on the change of grams remaining (pour slowly)
    action: float = 0.1  # (rad/s)^-2 per step on |u|^2
    angle_limit: float = 10.0  # 1/rad^2 per step outside [0, angle_max]
    angle_max: float = math.pi  # rad, upper joint limit

    def __post_init__(self):
        check_numbers(self, ("final_l2", "final_l1", "running_l2", "upright", "settle", "flow", "action",
                            "angle_limit"),
                      positive=False)
        check_numbers(self, ("final_l1_alpha", "angle_max"))
        check_ints(self, ("end_steps",), lo=0)


# TaskConfig fields made later, as a run recorded before them ran without them
# (gpsjax.experiment.upgrade_config); dotted: cost.flow is PouringCost.flow
TASK_ABSENT_FIELDS = {"pid_max_velocity": None, "cost.flow": 0.0,
                      # (runs at 457645f..91d4346 added the noise after the limit without it)
                      "pid_noise_after_limit": False}


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """The paper's experiment: T steps at `rate_hz`, `num_conditions` fills, a target, the cost."""

    horizon: int = 50  # T
    rate_hz: float = 2.0
    num_conditions: int = 10
    fill_min_g: float = 200.0
    fill_max_g: float = 400.0
    target_g: float = 100.0
    cost: PouringCost = PouringCost()
    # rad/s, the initial PID's command limit (the data's first controller and the PID
    # baseline), at most the rig's max_velocity; None: the rig's. A slow tilt starts GPS
    # in a slow pour, the only kind the delayed scale can stop precisely (RESULTS.md).
    pid_max_velocity: float | None = 0.1
    # the initial PID's exploration noise (GPSConfig.pid_noise) added after its command limit,
    # not before: with the slow tilt the limit clips the noise away for most of the pour (the
    # first fit then diverges), but the runs with it kept fewer steps (RESULTS.md); off
    pid_noise_after_limit: bool = False

    def __post_init__(self):
        check_ints(self, ("horizon", "num_conditions"))
        check_instances(self, cost=PouringCost)
        check_numbers(self, ("rate_hz", "fill_min_g", "fill_max_g", "target_g"), upper=1e6)
        if self.pid_max_velocity is not None:
            check_numbers(self, ("pid_max_velocity",))
        check_bools(self, ("pid_noise_after_limit",))
        _check(self.fill_min_g <= self.fill_max_g, "fill_min_g", self.fill_min_g,
               f"must not exceed fill_max_g={self.fill_max_g}")
        _check(self.target_g < self.fill_min_g, "target_g", self.target_g,
               f"the target must be less than the smallest fill (fill_min_g={self.fill_min_g})")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def fills(self) -> np.ndarray:
        """The conditions' initial fills in grams: [num_conditions]."""
        return np.linspace(self.fill_min_g, self.fill_max_g, self.num_conditions)

def check_compatible(rig: RigConfig, task: TaskConfig) -> None:
    """Cross-checks between the rig and the task; raises ValueError."""
    _check(task.fill_max_g <= rig.capacity_g, "fill_max_g", task.fill_max_g,
           f"above the cup's capacity pi R^2 H = {rig.capacity_g:.1f} g "
           f"(cup_radius_cm={rig.cup_radius_cm}, cup_height_cm={rig.cup_height_cm})")
    _check(_is_multiple(task.dt, 1.0 / rig.scale_rate_hz), "rate_hz", task.rate_hz,
           f"the control period must be a whole number of scale samples "
           f"(scale_rate_hz={rig.scale_rate_hz})")


def samples_per_control(rig: RigConfig, task: TaskConfig) -> int:
    return int(round(task.dt * rig.scale_rate_hz))
