"""Small glue shared by the notebooks in this folder and the tests that run them: settings,
labels, one-step predictions of a fitted model, the scale's lag, and running a notebook.
Not part of the library (the notebooks import it from their own folder; the tests add
notebooks/ to sys.path). The rig's picture is gpsjax.rig.render.render_rig.

Nothing here is part of the method; the notebooks use it to stay short. The
settings: with ``GPSJAX_NB_SMALL=1`` in the environment (the test suite sets it)
every notebook runs a tiny configuration (T = 10, 3 conditions, 1 iteration,
few inner steps), otherwise the paper's.
"""

from __future__ import annotations

import os
import sys

import jax.numpy as jnp
import numpy as np

from gpsjax.config import RigConfig, TaskConfig
from gpsjax.dynamics import LinearGaussianDynamics
from gpsjax.gps import GPSConfig
from gpsjax.rig.render import render_rig  # noqa: F401  (the notebooks' nbu.render_rig)
from gpsjax.tasks.pouring import tiny_configs

SMALL_ENV = "GPSJAX_NB_SMALL"
RIG_STATE_NAMES = ("angle (rad)", "remaining (g)", "change (g)", "cup (g)")
RIG_STATE_SYMBOLS = ("theta", "r", "dr", "m")


def small_settings() -> bool:
    """True when the environment asks for the tiny CI settings (GPSJAX_NB_SMALL=1)."""
    return os.environ.get(SMALL_ENV, "").strip().lower() not in ("", "0", "false", "no")


def gps_configs(small: bool | None = None) -> tuple[RigConfig, TaskConfig, GPSConfig]:
    """(rig, task, gps) configs of the walkthrough: the paper's, or a tiny one.

    The tiny one (T = 10, 3 conditions, n = 2, 2 inner steps, short fits and EM) is the
    configuration of tests/test_experiment.py, so the notebooks and that test compile
    the same programs and share them through the persistent compilation cache.
    """
    small = small_settings() if small is None else small
    return tiny_configs() if small else (RigConfig(), TaskConfig(), GPSConfig())


def rollouts_since(before, after):
    """The rollouts a GPS iteration added to the ring buffer, oldest first.

    before, after: GPSState (one seed) before and after the iteration, with X: [N, M, T+1, dx],
    U: [N, M, T, du], count: [N] rollouts written so far per condition.
    Returns (X: [N, S, T+1, dx], U: [N, S, T, du]), S = the rollouts added per condition.
    """
    added = np.asarray(after.count) - np.asarray(before.count)
    M = after.X.shape[1]
    if added.ndim != 1 or np.any(added != added[0]) or not 0 < added[0] <= M:
        raise ValueError(f"rollouts_since wants the same number (1..{M}) of new rollouts per condition, "
                         f"got {added}")
    slots = (np.asarray(before.count)[:, None] + np.arange(added[0])[None, :]) % M  # [N, S]
    rows = np.arange(after.X.shape[0])[:, None]
    return after.X[rows, slots], after.U[rows, slots]


def state_labels(n: int) -> list[str]:
    """Names of the entries of the augmented state x = [s_t, s_{t-1}, ..., s_{t-n+1}]: [4 n]."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"history n={n!r}: must be an integer >= 1")
    return [f"{sym}_t" if j == 0 else f"{sym}_t-{j}" for j in range(n) for sym in RIG_STATE_SYMBOLS]


def one_step_prediction(dynamics: LinearGaussianDynamics, X, U):
    """The model's mean one step ahead from observed states: F_t [x_t; u_t] + f_t.

    One condition: dynamics F [T, dx, dx+du], f [T, dx]; X: [..., T+1, dx] observed
    states, U: [..., T, du] controls (leading axes: rollouts) -> [..., T, dx], the
    predictions of X[..., 1:, :]. vmap over conditions.
    """
    T, dx, du = dynamics.T, dynamics.dx, dynamics.du
    if X.shape[-2:] != (T + 1, dx) or U.shape[-2:] != (T, du) or X.shape[:-2] != U.shape[:-2]:
        raise ValueError(f"one_step_prediction wants X: [..., {T + 1}, {dx}], U: [..., {T}, {du}] "
                         f"for this model; got X {X.shape}, U {U.shape}")
    xu = jnp.concatenate([X[..., :-1, :], U], axis=-1)
    return jnp.einsum("tij,...tj->...ti", dynamics.F, xu) + dynamics.f


def prediction_errors(dynamics: LinearGaussianDynamics, X, U):
    """(err, z): err = X[..., 1:, :] - one_step_prediction: [..., T, dx]; z = err divided
    by the model's predicted std sqrt(diag Sigma_t) (about N(0, 1) if the model is calibrated)."""
    err = X[..., 1:, :] - one_step_prediction(dynamics, X, U)
    std = jnp.sqrt(jnp.diagonal(dynamics.Sigma, axis1=-2, axis2=-1))
    return err, err / std


def scale_lag(poured, reading, dt: float, max_lag_s: float = 3.0, resolution_s: float = 0.05):
    """The lag (s) of the scale: the shift L minimizing mean (reading(t) - poured(t - L))^2.

    poured, reading: [T+1] grams at times t = k dt (poured = the true grams in the bowl
    and in flight; reading = what the scale reports). poured is linearly interpolated
    between control steps; shifts run over [0, max_lag_s] in steps of resolution_s, and
    only times t >= L enter the mean (poured before t = 0 is unknown).
    Returns (lag_s, shifts_s: [S], mse: [S]).
    """
    poured, reading = np.asarray(poured, np.float64), np.asarray(reading, np.float64)
    if poured.ndim != 1 or poured.shape != reading.shape or poured.shape[0] < 2:
        raise ValueError(f"scale_lag wants poured, reading: [T+1] with T >= 1; "
                         f"got {poured.shape}, {reading.shape}")
    if not dt > 0 or not resolution_s > 0 or not max_lag_s >= 0:
        raise ValueError(f"scale_lag wants dt, resolution_s > 0 and max_lag_s >= 0; "
                         f"got dt={dt!r}, resolution_s={resolution_s!r}, max_lag_s={max_lag_s!r}")
    t = np.arange(poured.shape[0]) * dt
    max_lag_s = min(max_lag_s, t[-1] - dt)  # keep at least two points in every mean
    shifts = np.arange(0.0, max_lag_s + 1e-12, resolution_s)
    mse = np.array([np.mean((reading[t >= L] - np.interp(t[t >= L] - L, t, poured)) ** 2)
                    for L in shifts])
    return float(shifts[np.argmin(mse)]), shifts, mse


def execute_notebook(path, cwd, *, env=None, timeout_s: float = 900.0, prepend=(), append=()):
    """Run a notebook top to bottom in a fresh python3 kernel (nbclient; a dev dependency).

    path: the .ipynb; cwd: the kernel's working directory; env: variables added to this
    process's environment for the kernel (e.g. {SMALL_ENV: "1"}); prepend, append: source of
    code cells run first, and last (in the same kernel: e.g. a cell again, after a change).
    The kernelspec's "python" is this interpreter (jupyter_client substitutes sys.executable). Raises nbclient's CellExecutionError when a cell raises.
    Returns (the executed notebook, its wall time in seconds).
    """
    import time

    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(os.fspath(path), as_version=4)
    # the notebooks import this module from their folder, wherever the kernel runs
    here = os.path.dirname(os.path.abspath(__file__))
    env = {**(env or {}), "PYTHONPATH": os.pathsep.join(
        p for p in (here, (env or {}).get("PYTHONPATH", os.environ.get("PYTHONPATH", ""))) if p)}
    nb.cells[0:0] = [nbformat.v4.new_code_cell(src) for src in prepend]
    nb.cells.extend(nbformat.v4.new_code_cell(src) for src in append)
    client = NotebookClient(nb, timeout=timeout_s, kernel_name="python3",
                            resources={"metadata": {"path": os.fspath(cwd)}})
    t0 = time.perf_counter()
    client.execute(env={**os.environ, **(env or {})})
    return nb, time.perf_counter() - t0


def notebook_text(nb) -> str:
    """Everything an executed notebook printed (stream outputs), concatenated."""
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def notebook_images(nb) -> int:
    """How many PNG images an executed notebook displayed."""
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
               for o in c.outputs)
