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
root of V(theta, h) = V, found by bisection (V is increasing in h), so an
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
_SIN_MIN = 0.05


def _S(a, R):
    """Area of the disk of radius R with x >= a (a in [-R, R])."""
    return R**2 * jnp.arccos(a / R) - a * jnp.sqrt(jnp.maximum(R**2 - a**2, 0.0))


def _G(a, R):
    """G(a) = int_a^R 2 sqrt(R^2 - x^2) (x - a) dx, extended linearly outside [-R, R]."""
    ac = jnp.clip(a, -R, R)
    g = (2.0 / 3.0) * jnp.maximum(R**2 - ac**2, 0.0) ** 1.5 - ac * _S(ac, R)
    return g - (a - ac) * _S(ac, R)


def volume_below(theta, h, R, H):
    """Water volume (cm^3) below a horizontal plane h cm above the lowest lip point."""
    s = jnp.maximum(jnp.sin(theta), _EPS)
    c = jnp.cos(theta)
    ac = jnp.maximum(jnp.abs(c), _EPS)
    m = s / ac
    a = R - (H * jnp.maximum(c, 0.0) + h) / s
    return m * (_G(a, R) - _G(a + H * ac / s, R))


def v_cap(theta, R, H):
    """V_cap(theta): what the cup holds with the surface through the lip. theta in [0, pi]."""
    full = jnp.pi * R**2 * H
    return jnp.where(theta <= _EPS, full, volume_below(theta, 0.0, R, H))


def head(theta, V, R, H):
    """Height (cm) of the water surface above the lowest lip point; 0 while V <= V_cap."""
    s = jnp.maximum(jnp.sin(theta), _EPS)
    hi0 = H * jnp.abs(jnp.cos(theta)) + 2.0 * R * s  # the whole cup lies below this plane

    def bisect(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        below = volume_below(theta, mid, R, H) < V
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    # This runs in every physics step. Unrolled on accelerators, where each iteration of a
    # rolled loop costs a kernel launch; rolled on the CPU, where unrolling made the rollout
    # 1.5x slower to compile and to run (10 conditions x 6 rollouts; same numbers either way).
    lo, hi = lax.fori_loop(0, _BISECTION_STEPS, bisect, (jnp.zeros_like(hi0), hi0),
                           unroll=jax.default_backend() != "cpu")
    h = 0.5 * (lo + hi)
    return jnp.where(V > v_cap(theta, R, H), h, 0.0)


def weir_flow(theta, h, R, Cd, g, threshold=0.0):
    """Outflow (cm^3/s) over the lip for head h (small-head weir over a circle)."""
    # Past 90 degrees the lip the water crosses is the whole rim: its curvature stays that
    # of the upright-facing circle, so sin is held at 1 rather than shrinking again.
    s = jnp.where(theta < jnp.pi / 2, jnp.maximum(jnp.sin(theta), _SIN_MIN), 1.0)
    he = jnp.where(h > threshold, h, 0.0)
    return Cd * (jnp.pi / 4.0) * jnp.sqrt(2.0 * g) * jnp.sqrt(2.0 * R / s) * he**2


def outflow(theta, V, dt, R, H, Cd, g, threshold=0.0):
    """Water leaving the cup during one physics step of length dt (never more than V)."""
    q = weir_flow(theta, head(theta, V, R, H), R, Cd, g, threshold)
    return jnp.clip(q * dt, 0.0, V)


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
