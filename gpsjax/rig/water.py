"""Water in a tilted cylindrical cup: volume below a plane, V_cap, head, weir outflow.

Pure jnp functions of scalars (vmap for batches), in cm, g (= cm^3) and s.

Geometry. A cylinder of radius R and height H is tilted by theta about a
horizontal axis; x in [-R, R] runs across the cup in the tilt direction, x = R
under the lowest point of the lip. A horizontal water surface at height h above
that lowest lip point fills, at each x, an axial length

    c > 0:  clip(m (x - a), 0, H),   a = R - (H c + h) / s,   m = s / c
    c < 0:  the same with a = R - h / s and m = s / |c|  (the cup is inverted)

with s = sin(theta), c = cos(theta). Integrating the chord width
2 sqrt(R^2 - x^2) over x gives the exact closed form

    V(theta, h) = m [G(a) - G(a + H |c| / s)],
    G(a) = int_a^R 2 sqrt(R^2 - x^2) (x - a) dx
         = (2/3) (R^2 - a^2)^(3/2) - a S(a),   S(a) = R^2 acos(a/R) - a sqrt(R^2 - a^2),

extended linearly (slope -S) outside [-R, R]. V_cap(theta) = V(theta, 0) is the
volume the cup holds with the surface through the lip; it equals DESIGN.md's
two-case formula and is 0 from theta = pi/2 on.

Head. DESIGN.md's h = (V - V_cap) / A_s with A_s = pi R^2 / cos(theta) starves
the flow past about 80 degrees (A_s blows up). Here h is instead the exact
root of V(theta, h) = V (V is increasing in h), found by safeguarded Newton
steps on dV/dh = the surface's area (bisection is kept as the reference), so an
inverted cup drains as fast as its head says.

Outflow. The small-head weir over a circular lip (DESIGN.md):
q = C_d (pi/4) sqrt(2 g) sqrt(2 R / sin(theta)) h^2, with sin(theta) clamped
away from 0 (and held at 1 past 90 degrees, where the whole rim is the lip) and no flow for h below the surface-tension threshold.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

_EPS = 1e-7  # clamps |cos|, sin away from 0 so every rate stays finite
_BISECTION_STEPS = 32  # halves a <= 30 cm bracket to below 1e-8 cm
_MAX_STEPS = 48  # safeguarded Newton steps of the head, at most (bisection alone needs 32)
_SIN_MIN = 0.05
# The Newton loop stops when a step moves h by less than max(1e-9, _TOL_EPS eps) of the
# bracket. In float64 that is 1e-9. In float32 (RigConfig.dtype) the volume's closed form
# cancels to about 1e-3 of the head (against float64's head on 20,000 random angles, volumes
# and guesses), so steps below 1.2e-4 of the bracket refine nothing; at 8 eps, 23 of those
# lanes ran to _MAX_STEPS, and vmapped, every lane waited for them.
_TOL_EPS = 1024


def _S(a, R):
    """Area of the disk of radius R with x >= a (a in [-R, R])."""
    return R**2 * jnp.arccos(a / R) - a * jnp.sqrt(jnp.maximum(R**2 - a**2, 0.0))


def _G(a, R):
    """G(a) = int_a^R 2 sqrt(R^2 - x^2) (x - a) dx, extended linearly outside [-R, R]."""
    ac = jnp.clip(a, -R, R)
    g = (2.0 / 3.0) * jnp.maximum(R**2 - ac**2, 0.0) ** 1.5 - ac * _S(ac, R)
    return g - (a - ac) * _S(ac, R)


def _plane(theta, h, R, H):
    """(s, |c|, a, a2) of the module docstring for the plane h above the lowest lip point:
    sin and |cos| clamped away from 0, and the chord coordinates where the plane meets the
    cup's two ends (V = (s / |c|) [G(a) - G(a2)])."""
    s = jnp.maximum(jnp.sin(theta), _EPS)
    c = jnp.cos(theta)
    ac = jnp.maximum(jnp.abs(c), _EPS)
    a = R - (H * jnp.maximum(c, 0.0) + h) / s
    return s, ac, a, a + H * ac / s


def volume_below(theta, h, R, H):
    """Water volume (cm^3) below a horizontal plane h cm above the lowest lip point."""
    s, ac, a, a2 = _plane(theta, h, R, H)
    return s / ac * (_G(a, R) - _G(a2, R))


def v_cap(theta, R, H):
    """V_cap(theta): what the cup holds with the surface through the lip. theta in [0, pi]."""
    full = jnp.pi * R**2 * H
    return jnp.where(theta <= _EPS, full, volume_below(theta, 0.0, R, H))


def surface_area(theta, h, R, H):
    """dV/dh (cm^2): the area of the water surface h cm above the lowest lip point.

    From V = m [G(a) - G(a2)] with G'(a) = -S(a) (the linear extension included) and
    da/dh = da2/dh = -1/s: dV/dh = (S(a) - S(a2)) / |c|.
    """
    _, ac, a, a2 = _plane(theta, h, R, H)
    S = lambda a: _S(jnp.clip(a, -R, R), R)
    return (S(a) - S(a2)) / ac


def _head_bracket(theta, R, H):
    """The whole cup lies below the plane this high above the lowest lip point."""
    return H * jnp.abs(jnp.cos(theta)) + 2.0 * R * jnp.maximum(jnp.sin(theta), _EPS)


def head_bisection(theta, V, R, H):
    """The head by 32 bisection steps on [0, bracket]: the reference for :func:`head`."""
    hi0 = _head_bracket(theta, R, H)

    def bisect(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        below = volume_below(theta, mid, R, H) < V
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = lax.fori_loop(0, _BISECTION_STEPS, bisect, (jnp.zeros_like(hi0), hi0))
    return jnp.where(V > v_cap(theta, R, H), 0.5 * (lo + hi), 0.0)


def head(theta, V, R, H, guess=None):
    """Height (cm) of the water surface above the lowest lip point; 0 while V <= V_cap.
    The head of :func:`head_steps`.
    """
    return head_steps(theta, V, R, H, guess)[0]


def head_steps(theta, V, R, H, guess=None):
    """(head, the Newton loop's steps): the head as :func:`head` computes it.

    The root of V(theta, h) = V by safeguarded Newton steps on
    dV/dh = the surface's area (a step leaving the bracket [0, h_max] that the signs so
    far allow is replaced by a bisection of it). The rig passes the previous physics
    step's head as `guess`: in 10 ms the head moves little, and Newton from there
    converges quadratically. Without a guess (or from a guess of 0, below onset) it
    starts from the tangent at the lip, h_0 = (V - V_cap) / A(0) (past 90 degrees,
    where A(0) = 0, from a level cup's sliver). tests/test_water.py
    bounds the difference from :func:`head_bisection` in every regime.
    """
    hi0 = _head_bracket(theta, R, H)
    cap = v_cap(theta, R, H)
    A0 = surface_area(theta, 0.0, R, H)
    # past 90 degrees A(0) = 0: a cup that held its water until then is nearly empty, and
    # the sliver along the lowest line of a level cylinder, V = (4/3) sqrt(2R) H h^(3/2),
    # is the better first guess
    sliver = (0.75 * V / (jnp.sqrt(2.0 * R) * H)) ** (2.0 / 3.0)
    tangent = jnp.clip(jnp.where(A0 > _EPS, (V - cap) / jnp.maximum(A0, _EPS), sliver), 0.0, hi0)
    h0 = tangent if guess is None else jnp.where(guess > 0, jnp.clip(guess, 0.0, hi0), tangent)
    tol = max(1e-9, _TOL_EPS * float(jnp.finfo(jnp.result_type(hi0)).eps)) * hi0  # (see _TOL_EPS)

    def newton(c):
        h, lo, hi, _, k = c
        f = volume_below(theta, h, R, H) - V
        lo, hi = jnp.where(f < 0, h, lo), jnp.where(f < 0, hi, h)
        A = surface_area(theta, h, R, H)
        step = h - f / jnp.where(A > _EPS, A, 1.0)
        # XLA may evaluate f twice with different rounding (fusions, FMA): at the root the
        # sign that moved the bracket and the step can disagree by an ulp. Steps within
        # tol of the bracket are Newton steps, so a converged h stays where it is.
        inside = (A > _EPS) & (step >= lo - tol) & (step <= hi + tol)
        new = jnp.where(inside, jnp.clip(step, lo, hi), 0.5 * (lo + hi))
        return new, lo, hi, jnp.abs(new - h), k + 1

    # until a step moves h by less than tol (after a Newton step the error is then far
    # below it; after a bisection step the bracket bounds it), at most _MAX_STEPS. vmapped,
    # the loop runs until its slowest lane has converged: two or three steps in a pour.
    go = lambda c: (c[3] > tol) & (c[4] < _MAX_STEPS)
    # Below onset the head is 0 whatever the loop would find, so such a lane starts converged
    # (its last move 0). Started from its guess, a lane that has just tilted back below
    # onset bisected down towards 0 for 12-21 steps, and vmapped, every lane waited for it:
    # half of the head's steps in a run's later rollouts (benchmarks/notes/speed_onset.after.md).
    above = V > cap
    c0 = (jnp.where(above, h0, 0.0), jnp.zeros_like(hi0), hi0, jnp.where(above, hi0, 0.0), 0)
    h, _, _, _, steps = lax.while_loop(go, newton, c0)
    return jnp.where(above, h, 0.0), steps


def weir_flow(theta, h, R, Cd, g, threshold=0.0):
    """Outflow (cm^3/s) over the lip for head h (small-head weir over a circle)."""
    # Past 90 degrees the lip the water crosses is the whole rim: its curvature stays that
    # of the upright-facing circle, so sin is held at 1 rather than shrinking again.
    s = jnp.where(theta < jnp.pi / 2, jnp.maximum(jnp.sin(theta), _SIN_MIN), 1.0)
    he = jnp.where(h > threshold, h, 0.0)
    return Cd * (jnp.pi / 4.0) * jnp.sqrt(2.0 * g) * jnp.sqrt(2.0 * R / s) * he**2


def outflow_and_head(theta, V, dt, R, H, Cd, g, threshold=0.0, guess=None):
    """(grams leaving the cup during one physics step of length dt, never more than V;
    the head, cm). guess: a nearby head (the previous step's), see :func:`head`."""
    h = head(theta, V, R, H, guess)
    return jnp.clip(weir_flow(theta, h, R, Cd, g, threshold) * dt, 0.0, V), h


def outflow(theta, V, dt, R, H, Cd, g, threshold=0.0):
    """Water leaving the cup during one physics step of length dt (never more than V)."""
    return outflow_and_head(theta, V, dt, R, H, Cd, g, threshold)[0]


def onset_angle(V, R, H):
    """Tilt (rad) at which a cup holding V starts to pour: V_cap(theta) = V.

    Closed form while the surface still covers the bottom (V >= pi R^2 H / 2):
    theta = atan((H - V / (pi R^2)) / R); bisection on the monotone V_cap otherwise.
    """
    full = jnp.pi * R**2 * H
    closed = jnp.arctan((H - V / (jnp.pi * R**2)) / R)

    def bisect(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        holds = v_cap(mid, R, H) > V  # still below onset
        return jnp.where(holds, mid, lo), jnp.where(holds, hi, mid)

    lo, hi = lax.fori_loop(0, 60, bisect, (jnp.zeros_like(closed), jnp.full_like(closed, jnp.pi / 2)))
    return jnp.where(V >= full / 2, closed, 0.5 * (lo + hi))
