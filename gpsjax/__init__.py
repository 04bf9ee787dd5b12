"""gpsjax: guided policy search with delayed sensor measurements, in JAX.

The whole package computes in float64. Grams (up to a few hundred), radians
and their squares meet in the same covariance matrices and Riccati recursions,
and the mass balance of the rig is checked to 1e-3 g over thousands of physics
steps; float32 is not enough for either. Importing gpsjax therefore turns on
``jax_enable_x64`` before any array is made.

``gpsjax.load_policy(run_dir, seed=0, step=None)``: a trained run's policy
(``gpsjax.trained``; imported on first use).
"""

import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"


def __getattr__(name):
    if name == "load_policy":  # lazily: gpsjax.trained imports the whole package
        from gpsjax.trained import load_policy

        return load_policy
    raise AttributeError(f"module 'gpsjax' has no attribute {name!r}")
