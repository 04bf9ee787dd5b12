"""The wrist and cup in MuJoCo MJX: a hinge driven by a torque-limited velocity actuator.

The cup is a cylinder whose axis passes through the hinge at its mid-height
(the gripper holds it there), so the empty cup is balanced. The water is not a
body: it loads the joint as a generalized force (qfrc_applied) equal to the
gravity torque of its mass about the hinge, so the commanded velocity is
tracked through the actuator's finite gain and torque limit, not obeyed.

Solver: one CG iteration (see SOLVER_ITERATIONS, SOLVER); the mass matrix sparse (JACOBIAN).

Integrator: semi-implicit Euler. With the default inertia (armature 0.25 kg m^2)
and gain (kv = 5) the actuator's time constant is 50 ms, five physics steps, so
the explicit treatment is stable; and it treats a force clipped at the torque
limit as the constant it is, where implicitfast keeps the gain's derivative of a
saturated force (MJX and MuJoCo then even disagree on saturated steps).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import mujoco
from mujoco import mjx

from gpsjax.config import RigConfig

_G_SI = 9.81
# The constraint solver sees one hinge and its two limit rows: the problem is a 1-D convex
# piecewise quadratic, which one solver iteration with one line-search step solves (to 1e-9
# rad of MuJoCo's default 100 / 50 Newton iterations over 2,500 random steps with both limits
# hit; tests/test_rig.py pins it). MJX runs the solver's loops to their bounds on a batch,
# and the defaults made the solver 90% of a physics step.
SOLVER_ITERATIONS = 1
SOLVER_LS_ITERATIONS = 1
# CG, not Newton: in one dimension both search directions point the same way and the line
# search finds the same step (1.6e-10 rad of the defaults, as one Newton iteration), but
# Newton factors its 1 x 1 Hessian with LAPACK (potrf, trsm) per lane, three calls a step.
SOLVER = "CG"
# The mass matrix as MJX's sparse (pure-JAX) LDL: for one dof it is a division, where the
# dense path calls LAPACK on a 1 x 1 matrix per lane, several times a step. With both, a
# physics step calls no LAPACK; on the CPU one of 180 lanes takes 40 % less time than with
# Newton and the dense matrix. The states agree with those to rounding, 3e-10 rad at most
# where a joint limit binds (tests/test_rig.py); the grams poured per step, to 1e-11 g.
JACOBIAN = "sparse"


def mjcf(cfg: RigConfig) -> str:
    """The MJCF of the wrist and cup (SI units; radians)."""
    r = cfg.cup_radius_cm / 100.0
    half_h = cfg.cup_height_cm / 200.0
    return f"""
<mujoco model="pouring_wrist">
  <compiler angle="radian"/>
  <option timestep="{cfg.physics_dt}" integrator="Euler" gravity="0 0 -9.81"
          iterations="{SOLVER_ITERATIONS}" ls_iterations="{SOLVER_LS_ITERATIONS}"
          solver="{SOLVER}" jacobian="{JACOBIAN}"/>
  <worldbody>
    <body name="cup" pos="0 0 0.4">
      <joint name="wrist" type="hinge" axis="0 1 0" limited="true"
             range="{cfg.joint_min} {cfg.joint_max}" armature="{cfg.armature}"/>
      <geom name="cup" type="cylinder" size="{r} {half_h}" mass="{cfg.cup_mass_kg}"
            contype="0" conaffinity="0" rgba="0.8 0.8 0.9 0.6"/>
    </body>
    <geom name="bowl" type="cylinder" size="0.08 0.02" pos="0.1 0 0.05" contype="0"
          conaffinity="0" rgba="0.6 0.4 0.3 1"/>
  </worldbody>
  <actuator>
    <velocity name="wrist_velocity" joint="wrist" kv="{cfg.actuator_kv}"
              ctrlrange="{-cfg.max_velocity} {cfg.max_velocity}" ctrllimited="true"
              forcerange="{-cfg.torque_limit} {cfg.torque_limit}" forcelimited="true"/>
  </actuator>
</mujoco>
"""


def mj_model(cfg: RigConfig) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(mjcf(cfg))


def mjx_model(cfg: RigConfig):
    """The MJX model, explicitly on MJX's JAX implementation."""
    return mjx.put_model(mj_model(cfg), impl="jax")


def water_torque(theta, water_g, cfg: RigConfig):
    """Gravity torque (N m) of the water about the hinge; it pulls the cup upright.

    The water's centre of mass sits on the cup's axis at half its (upright) fill
    height, a lever of H/2 - fill/2 below the hinge; the tilt's effect on the
    centre of mass is neglected (a load the controller must overcome, not a model
    GPS sees).
    """
    fill_h = water_g / (math.pi * cfg.cup_radius_cm**2)
    lever_m = (cfg.cup_height_cm / 2.0 - fill_h / 2.0) / 100.0
    return -(water_g / 1000.0) * _G_SI * lever_m * jnp.sin(theta)


def step(model, data, u, water_g, cfg: RigConfig):
    """One physics step with velocity command u (rad/s) and the water's load."""
    data = data.replace(
        ctrl=jnp.reshape(u, (1,)).astype(data.ctrl.dtype),
        qfrc_applied=jnp.reshape(water_torque(data.qpos[0], water_g, cfg), (1,)),
    )
    return mjx.step(model, data)
