"""The water model against numerical integration and closed forms."""

import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, optimize

from gpsjax.rig import water

R, H = 4.0, 12.0
CD, G = 0.6, 981.0


def quad_volume(theta, h):
    """Volume below the plane h above the lowest lip point, by direct integration over
    the chord coordinate x of the cup's fill length along its axis (float64 SciPy)."""
    s, c = math.sin(theta), math.cos(theta)

    def length(x):
        # points (x, z) of the cup with z c - x s <= H c - R s + h
        if abs(c) < 1e-12:
            return H if (R - x) * s <= h else 0.0
        if c > 0:
            return min(max(H - (R - x) * s / c + h / c, 0.0), H)
        return min(max(h / -c - (R - x) * s / -c, 0.0), H)

    val, _ = integrate.quad(lambda x: 2 * math.sqrt(R * R - x * x) * length(x), -R, R,
                            limit=200, points=[R - H * c / s if s > 0 else 0.0])
    return val


@pytest.mark.parametrize("theta", [0.3, 0.7, 0.9, 1.2, 1.5])
def test_v_cap_matches_integration(theta):
    assert float(water.v_cap(theta, R, H)) == pytest.approx(quad_volume(theta, 0.0), rel=1e-6, abs=1e-6)


def test_v_cap_zero_past_90_degrees_and_full_upright():
    assert float(water.v_cap(0.0, R, H)) == pytest.approx(math.pi * R**2 * H)
    for th in [math.pi / 2 + 0.01, 2.0, 3.0]:
        assert abs(float(water.v_cap(th, R, H))) < 1e-9


@pytest.mark.parametrize("theta,h", [(0.8, 0.3), (1.3, 1.0), (1.9, 0.5), (2.5, 2.0)])
def test_volume_below_plane_matches_integration(theta, h):
    """The head inversion relies on V(theta, h) for h > 0, also for an inverted cup."""
    assert float(water.volume_below(theta, h, R, H)) == pytest.approx(quad_volume(theta, h), rel=1e-6)


def test_design_onset_angles():
    """DESIGN.md: pouring starts at about 64.9 / 56.4 / 45.3 degrees for 200 / 300 / 400 ml."""
    got = np.degrees(np.asarray(water.onset_angle(jnp.array([200.0, 300.0, 400.0]), R, H)))
    np.testing.assert_allclose(got, [64.9, 56.4, 45.3], atol=0.05)


@pytest.mark.parametrize("V", [160.0, 250.0, 310.0, 350.0, 400.0, 500.0])
def test_onset_angle_is_where_v_cap_equals_fill(V):
    th = float(water.onset_angle(V, R, H))
    ref = optimize.brentq(lambda t: quad_volume(t, 0.0) - V, 1e-6, math.pi / 2 - 1e-9, xtol=1e-13)
    assert th == pytest.approx(ref, abs=1e-7)
    if V >= math.pi * R**2 * H / 2:  # the closed form branch
        assert th == pytest.approx(math.atan((H - V / (math.pi * R**2)) / R), abs=1e-12)


@pytest.mark.parametrize("V", [200.0, 300.0, 400.0])
def test_no_outflow_below_onset_and_flow_above(V):
    th = float(water.onset_angle(V, R, H))
    below = np.linspace(0.0, th - 1e-4, 50)
    out = jax.vmap(lambda t: water.outflow(t, V, 0.01, R, H, CD, G))(below)
    assert np.all(np.asarray(out) == 0.0)
    assert float(water.outflow(th + 0.02, V, 0.01, R, H, CD, G)) > 0.0


def test_head_inverts_volume():
    rng = np.random.default_rng(0)
    for _ in range(10):
        th = rng.uniform(0.5, 3.0)
        V = rng.uniform(50, 400)
        h = float(water.head(th, V, R, H))
        if V > float(water.v_cap(th, R, H)):
            assert float(water.volume_below(th, h, R, H)) == pytest.approx(V, rel=1e-8)
        else:
            assert h == 0.0


@pytest.mark.parametrize("V", [200.0, 300.0, 400.0])
def test_outflow_grows_with_tilt_past_onset(V):
    """From the onset to well past 90 degrees (beyond about 130 degrees the water spreads
    over the inverted mouth and the head above the lowest lip point shrinks again)."""
    th0 = float(water.onset_angle(V, R, H))
    thetas = np.linspace(th0 + 0.01, math.radians(125), 60)
    q = np.asarray(jax.vmap(lambda t: water.outflow(t, V, 0.01, R, H, CD, G))(thetas))
    assert np.all(np.diff(q) > 0), q


def test_inverted_cup_empties_within_seconds():
    """DESIGN.md's end-to-end check: tipped to 120 degrees, a full cup empties in a few seconds."""
    def body(V, _):
        return V - water.outflow(math.radians(120), V, 0.01, R, H, CD, G), V

    _, Vs = jax.lax.scan(body, jnp.float64(400.0), None, length=500)  # 5 s
    Vs = np.asarray(Vs)
    assert Vs[-1] < 1.0 and np.all(Vs >= 0)


def test_outflow_finite_and_bounded_everywhere():
    th = jnp.linspace(0.0, math.pi, 101)
    V = jnp.linspace(0.0, 600.0, 31)
    out = jax.vmap(lambda t: jax.vmap(lambda v: water.outflow(t, v, 0.01, R, H, CD, G))(V))(th)
    out = np.asarray(out)
    assert np.all(np.isfinite(out)) and np.all(out >= 0) and np.all(out <= np.asarray(V)[None] + 1e-12)


def test_surface_area_is_dV_dh():
    """The closed-form surface area against a centred difference of V(theta, h)."""
    rng = np.random.default_rng(11)
    th = rng.uniform(0.05, 3.1, 400)
    h = rng.uniform(0.01, 6.0, 400)
    e = 1e-5
    area = np.asarray(jax.vmap(lambda t, x: water.surface_area(t, x, R, H))(th, h))
    vb = jax.vmap(lambda t, x: water.volume_below(t, x, R, H))
    fd = (np.asarray(vb(th, h + e)) - np.asarray(vb(th, h - e))) / (2 * e)
    np.testing.assert_allclose(area, fd, rtol=1e-5, atol=1e-4)


def test_a_lane_just_below_onset_takes_no_newton_step():
    """A cup tilted back below onset with last step's (positive) head as its guess: head 0
    with no Newton step (it bisected towards 0 for 12-21 steps, and a vmapped loop waits for
    its slowest lane). Lanes above onset, warm-started, converge in at most 3 steps; each
    lane's head is what it is with the other lanes' guesses changed (only the trip count
    depends on them)."""
    rng = np.random.default_rng(7)
    n = 400
    th = rng.uniform(0.6, 1.3, n)
    cap = np.asarray(jax.vmap(lambda t: water.v_cap(t, R, H))(th))
    below = rng.uniform(size=n) < 0.5
    V = np.where(below, cap * (1 - rng.uniform(1e-6, 0.01, n)), cap + rng.uniform(1.0, 20.0, n))
    prev = np.asarray(jax.vmap(lambda t, v: water.head(t, v, R, H))(th + 0.003, V))  # 10 ms before
    guess = np.where(below, rng.uniform(0.01, 0.3, n), prev)
    batch = jax.jit(jax.vmap(lambda t, v, g: water.head_steps(t, v, R, H, g)))
    h, steps = map(np.asarray, batch(th, V, guess))
    assert np.all(h[below] == 0.0) and np.all(steps[below] == 0)
    assert np.all(h[~below] > 0) and steps[~below].max() <= 3
    h0, _ = map(np.asarray, batch(th, V, np.where(below, 0.0, guess)))  # the same program
    np.testing.assert_array_equal(h0, h)
    ref = np.asarray(jax.vmap(lambda t, v: water.head_bisection(t, v, R, H))(th, V))
    np.testing.assert_allclose(h, ref, rtol=0, atol=5e-9)


@pytest.mark.parametrize("regime,theta,volume", [
    ("upright", (0.0, 0.3), (1.0, 603.0)),
    ("tilted", (0.3, 1.5), (1.0, 603.0)),
    ("level", (1.5, 1.65), (1.0, 603.0)),
    ("past 90 degrees", (1.65, 3.1), (1.0, 603.0)),
    ("nearly empty, level", (1.5, 1.65), (1e-3, 1.0)),
    ("nearly empty, past 90 degrees", (1.65, 3.1), (1e-3, 1.0)),
])
def test_fast_head_matches_bisection(regime, theta, volume):
    """The Newton head equals the bisection to its precision (~3e-9 cm on a 14 cm
    bracket), cold and warm-started from the head of a state 10 ms earlier (up to 0.01
    rad less tilt, up to 2 % more water), on random states of every regime."""
    rng = np.random.default_rng(zlib.crc32(regime.encode()))  # hash() of a str changes per process
    n = 3000
    th = rng.uniform(*theta, n)
    V = rng.uniform(*volume, n)
    bis = jax.jit(jax.vmap(lambda t, v: water.head_bisection(t, v, R, H)))
    ref = np.asarray(bis(th, V))
    guess = bis(np.maximum(th - rng.uniform(0, 0.01, n), 0.0), V * (1 + rng.uniform(0, 0.02, n)))
    warm = np.asarray(jax.jit(jax.vmap(lambda t, v, g: water.head(t, v, R, H, g)))(th, V, guess))
    cold = np.asarray(jax.jit(jax.vmap(lambda t, v: water.head(t, v, R, H)))(th, V))
    assert (ref > 0).mean() > 0.02  # the regime has flowing states (upright: ~4 %)
    np.testing.assert_allclose(warm, ref, rtol=0, atol=5e-9)
    np.testing.assert_allclose(cold, ref, rtol=0, atol=5e-9)
