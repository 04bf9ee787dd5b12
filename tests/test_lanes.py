"""gpsjax.control.lanes.only_where against a per-lane NumPy select, under nested vmaps, jit and none."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.control.lanes import only_where


def fn(a):
    """A lane's work: a pytree in, a pytree with other shapes and dtypes out."""
    x, y = a
    return {"s": jnp.sum(x * x) + y, "v": jnp.cumsum(x)[::-1] * y}, (jnp.argmax(x) + 1).astype(jnp.int32)


def reference(need, x, y):
    """fn where need, else the fallback (0s, -1), lane by lane in NumPy."""
    out_s, out_v, out_i = np.zeros(need.shape), np.zeros(x.shape), np.full(need.shape, -1)
    for i in np.ndindex(need.shape):
        if need[i]:
            out_s[i] = np.sum(x[i] ** 2) + y[i]
            out_v[i] = np.cumsum(x[i])[::-1] * y[i]
            out_i[i] = np.argmax(x[i]) + 1
    return out_s, out_v, out_i


def lane(need, x, y):
    fallback = ({"s": jnp.zeros((), x.dtype), "v": jnp.zeros_like(x)}, jnp.full((), -1, jnp.int32))
    return only_where(need, fn, (x, y), fallback)


@pytest.mark.parametrize("p", [0.0, 0.1, 0.5, 1.0])  # none, one round or several (M = 2 of 35), all
def test_only_where_equals_per_lane_select(p):
    rng = np.random.default_rng(int(100 * p))
    need = rng.random((5, 7)) < p
    x, y = rng.standard_normal((5, 7, 4)), rng.standard_normal((5, 7))
    twice = jax.jit(jax.vmap(jax.vmap(lane)))
    (d, i) = twice(need, x, y)
    s, v, i_ref = reference(need, x, y)
    np.testing.assert_allclose(d["s"], s, rtol=1e-14)
    np.testing.assert_allclose(d["v"], v, rtol=1e-14)
    np.testing.assert_array_equal(i, i_ref)
    # an operand the outer vmap does not batch (y shared by the rows) is broadcast
    (d2, _) = jax.jit(jax.vmap(jax.vmap(lane), in_axes=(0, 0, None)))(need, x, y[0])
    s2, _, _ = reference(need, x, np.broadcast_to(y[0], y.shape))
    np.testing.assert_allclose(d2["s"], s2, rtol=1e-14)
    # one lane, no vmap: a cond, eager and jitted alike
    for k in range(3):
        got = lane(jnp.asarray(need[0, k]), x[0, k], y[0, k])
        jit = jax.jit(lane)(need[0, k], x[0, k], y[0, k])
        np.testing.assert_allclose(got[0]["s"], s[0, k], rtol=1e-14)
        assert int(got[1]) == int(jit[1]) == i_ref[0, k]


def test_only_where_bad_share():
    with pytest.raises(ValueError, match="share=0"):
        only_where(jnp.asarray(True), fn, (jnp.ones(3), 1.0), None, share=0)
