"""The falling stream's delay line and the scale: moving-average FIR, quantization, noise.

Pure jnp functions on fixed-size buffers (their lengths come from the config, so
the same program serves every drawn window).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def fall_push(buffer, poured):
    """Advance the stream by one physics step.

    buffer: [D] grams in flight, buffer[0] lands next; poured: grams leaving the lip now.
    Returns (buffer, landed): the new buffer and the grams that reached the bowl.
    """
    landed = buffer[0]
    return jnp.concatenate([buffer[1:], jnp.reshape(poured, (1,))]), landed


def fir_push(buffer, sample):
    """Add the newest internal sample. buffer: [W_max], newest first."""
    return jnp.concatenate([jnp.reshape(sample, (1,)), buffer[:-1]])


def fir_output(buffer, window):
    """Moving average of the newest `window` samples. buffer: [W_max]; window: int in [1, W_max].

    A step in the bowl's mass reaches the output in full `window` samples later:
    this is the scale's delay.
    """
    taps = (jnp.arange(buffer.shape[0]) < window).astype(buffer.dtype)
    return jnp.dot(taps, buffer) / window


def read(filtered, key, noise_g, quantum_g):
    """The 2 Hz readout: Gaussian noise, then quantization to the display step."""
    noisy = filtered + noise_g * jax.random.normal(key, (), dtype=jnp.result_type(filtered))
    return quantum_g * jnp.round(noisy / quantum_g)


def draw_window(key, min_samples, max_samples):
    """The FIR window in internal samples, uniform over [min_samples, max_samples]."""
    return jax.random.randint(key, (), min_samples, max_samples + 1)
