"""The results of a run: one row per iteration, the summary RESULTS.md reports, and the
record of where and with what it ran (versions, device, compilation cache)."""

from __future__ import annotations

import math
import os
from importlib import metadata
from pathlib import Path
from typing import Optional

import jax
import numpy as np

import gpsjax
from gpsjax import health
from gpsjax.tasks.pouring import TOLERANCE_G

# diagnostics reduced over seeds and conditions by their worst value, not their mean
_WORST = {"ilqg_status": "ilqg_status_max", "dynamics_status": "dynamics_status_max",
          "policy_fit_status": "policy_fit_status_max"}


def finite_or_none(x):
    """x with every non-finite float (NaN, inf; nested in lists, tuples and dicts) as None:
    results.json is strict JSON."""
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# Student's t, two-sided 95 %: the 97.5 % quantile for 1-30 degrees of freedom
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
         2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
         2.052, 2.048, 2.045, 2.042)


def t975(df: int) -> float:
    """The 97.5 % quantile of Student's t with df >= 1 degrees of freedom: tabled to 30, the
    Cornish-Fisher expansion beyond (within 1e-4 there)."""
    if df < 1:
        raise ValueError(f"df={df!r}: a t interval needs at least 2 values")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959963984540054
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def mean_interval(x) -> tuple[float, float]:
    """The mean of the finite entries of x (None: missing) and the half-width of its 95 % t
    interval (0 for one entry; (nan, 0) for none): the interval over seeds every table
    and figure of the project reports."""
    x = np.asarray([np.nan if v is None else v for v in np.ravel(np.asarray(x, object))], np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan"), 0.0
    if x.size == 1:
        return float(x[0]), 0.0
    return float(x.mean()), float(t975(x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))


def robustness(eval_errors, tolerance: float = TOLERANCE_G) -> dict:
    """Per seed, the held policy's errors on the eval draws: eval_errors [K, N, D] (g) ->
    lists of K: mean_abs_error_g, p90_abs_error_g (90th percentile of |error| over the
    N D rollouts), max_abs_error_g, within_tolerance (the fraction within +-tolerance),
    converged (every draw of every condition within it); and per_condition_mean_abs_g
    [K][N]. NaN rollouts count as outside the tolerance (and make the statistics NaN)."""
    a = np.abs(np.asarray(eval_errors, np.float64))
    K = a.shape[0]
    flat = a.reshape(K, -1)
    with np.errstate(invalid="ignore"):
        inside = np.where(np.isfinite(flat), flat <= tolerance, False)
        return {"mean_abs_error_g": flat.mean(1).tolist(),
                "p90_abs_error_g": np.percentile(flat, 90, axis=1).tolist(),
                "max_abs_error_g": flat.max(1).tolist(),
                "within_tolerance": inside.mean(1).tolist(),
                "converged": inside.all(1).tolist(),
                "per_condition_mean_abs_g": a.mean(2).tolist()}


def iteration_row(i: int, metrics: dict, wall_s: float, seed: int = 0) -> dict:
    """One entry of results["iterations"] from the [K, ...] metrics of iteration i.

    Non-finite numbers are None (null); "status" is "ok" or "nonfinite", "nonfinite"
    the names of the non-finite quantities (gpsjax.health, in the order the iteration
    computes them) and "nonfinite_seeds" the seeds' values (seed + k) that hold them.
    """
    e = np.asarray(metrics["errors_g"], np.float64)  # [K, N]
    K = e.shape[0]
    ev = np.asarray(metrics["eval_errors_g"], np.float64)  # [K, N, D]
    mask = np.asarray(metrics.get("nonfinite", np.zeros(K, np.int32))).reshape(K)
    bad = health.names(int(np.bitwise_or.reduce(mask)))
    with np.errstate(invalid="ignore"):
        row = {
            "iteration": int(i),
            "errors_g": (e[0] if K == 1 else e).tolist(),
            "mean_abs_error_g": float(np.mean(np.abs(e))),
            "max_abs_error_g": float(np.max(np.abs(e))),
            "std_error_g": float(np.std(e)),
            "cost": float(np.mean(metrics["cost"])),
            # the held policy on the run's D fixed scale-delay draws per condition
            "eval_errors_g": (ev[0] if K == 1 else ev).tolist(),
            "eval": robustness(ev),
            "wall_s": float(wall_s),
            "status": "nonfinite" if bad else "ok",
            "nonfinite": bad,
            "nonfinite_seeds": [seed + k for k in range(K) if mask[k]],
            # every other metric of the iteration, as its mean over seeds and conditions
            # (the statuses: the worst; nonfinite: the union of the seeds' masks)
            "diagnostics": {_WORST.get(k, k): _reduce(k, v.reshape(1, -1))[0].item()
                            for k, v in _diagnostics(metrics)},
            # the same per seed ([K] lists; with K = 1 too): which seeds diverged, kept a step
            "diagnostics_per_seed": {_WORST.get(k, k): _reduce(k, v.reshape(K, -1)).tolist()
                                     for k, v in _diagnostics(metrics)},
        }
    return finite_or_none(row)


def _diagnostics(metrics: dict):
    """The metrics that "diagnostics" reduces: all but the errors and the costs."""
    return [(k, np.asarray(v)) for k, v in sorted(metrics.items())
            if k not in ("errors_g", "cost", "eval_errors_g", "candidate_eval_errors_g")]


def _reduce(k: str, v: np.ndarray) -> np.ndarray:
    """A diagnostic v: [B, M] reduced over M -> [B]: the statuses by their worst value,
    nonfinite by the union of its bit masks, the rest by the mean."""
    if k in _WORST:
        return np.max(v, axis=1).astype(np.int64)
    if k == "nonfinite":
        return np.bitwise_or.reduce(v.astype(np.int64), axis=1)
    return np.mean(v, axis=1)


def errors_array(results: dict) -> np.ndarray:
    """The errors of every iteration as [I, K, N] (K = 1 for a single-seed run)."""
    e = np.asarray([r["errors_g"] for r in results["iterations"]], np.float64)  # null -> NaN
    return e[:, None, :] if e.ndim == 2 else e


def _first(mask: np.ndarray, its: np.ndarray):
    """First iteration where mask: [I] holds, or None."""
    return int(its[np.argmax(mask)]) if mask.any() else None


def _first_staying(mask: np.ndarray, its: np.ndarray):
    """First iteration from which mask: [I] holds to the end, or None."""
    if not mask.size or not mask[-1]:
        return None
    bad = np.nonzero(~mask)[0]
    return int(its[bad[-1] + 1]) if bad.size else int(its[0])


def summarize(results: dict, tolerance: float = TOLERANCE_G, by: int = 33) -> dict:
    """What RESULTS.md reports, per seed (lists of K; scalars when K = 1):

    converged_iteration: the first iteration with every |error| <= tolerance;
    converged_stays_iteration: the first from which that holds to the last iteration;
    std_below_tol_iteration / std_below_tol_stays_iteration: the same for the std over
    conditions < tolerance; final_mean_abs_error_g, final_max_abs_error_g; and
    seeds_converged_by: how many seeds converged at iteration `by` (33, the paper's) or earlier.
    """
    e = errors_array(results)  # [I, K, N] (NaN where a row holds null)
    its = np.asarray([r["iteration"] for r in results["iterations"]])
    K = e.shape[1] if e.size else results["config"]["experiment"]["seeds"]
    ok = np.all(np.abs(e) <= tolerance, axis=-1)  # [I, K]
    std_ok = np.std(e, axis=-1) < tolerance
    per = {
        "converged_iteration": [_first(ok[:, k], its) for k in range(K)],
        "converged_stays_iteration": [_first_staying(ok[:, k], its) for k in range(K)],
        "std_below_tol_iteration": [_first(std_ok[:, k], its) for k in range(K)],
        "std_below_tol_stays_iteration": [_first_staying(std_ok[:, k], its) for k in range(K)],
        "final_mean_abs_error_g": [float(np.mean(np.abs(e[-1, k]))) if e.size else None for k in range(K)],
        "final_max_abs_error_g": [float(np.max(np.abs(e[-1, k]))) if e.size else None for k in range(K)],
    }
    rows = [r for r in results["iterations"] if r.get("eval")]
    if rows:  # robustness on the eval draws: the first iteration from which every draw of
        # every condition stays within the tolerance, and the final policy's statistics
        conv = np.asarray([[bool(c) for c in r["eval"]["converged"]] for r in rows])  # [I, K]
        its_e = np.asarray([r["iteration"] for r in rows])
        per["eval_converged_iteration"] = [_first(conv[:, k], its_e) for k in range(K)]
        per["eval_converged_stays_iteration"] = [_first_staying(conv[:, k], its_e) for k in range(K)]
        for key in ("mean_abs_error_g", "p90_abs_error_g", "max_abs_error_g", "within_tolerance"):
            per["final_eval_" + key] = rows[-1]["eval"][key]
    out = {k: (v[0] if K == 1 else v) for k, v in per.items()}
    out["tolerance_g"] = tolerance
    out["seeds_converged_by"] = {"iteration": by, "seeds": sum(
        c is not None and c <= by for c in per["converged_iteration"]), "of": K}
    return finite_or_none(out)


def dist_version(dist: str) -> Optional[str]:
    """The installed version of the distribution `dist`, or None if it is not installed."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def versions() -> dict:
    out = {}
    for key, dist in (("jax", "jax"), ("jaxlib", "jaxlib"), ("flax", "flax"), ("optax", "optax"),
                      ("orbax", "orbax-checkpoint"), ("mujoco", "mujoco"), ("mjx", "mujoco-mjx"),
                      ("numpy", "numpy"), ("gpsjax", "gpsjax")):
        out[key] = dist_version(dist)
    if out["gpsjax"] is None:
        out["gpsjax"] = gpsjax.__version__
    out["gpsjax_git"] = _git_commit()
    return out


def _git_commit() -> Optional[str]:
    """The source tree's commit (+ "-dirty" with uncommitted changes), or None outside git."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "gpsjax"],
                               cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "")


def default_cache_dir() -> Path:
    """Where the CLI keeps JAX's persistent compilation cache: $XDG_CACHE_HOME/gpsjax/jax
    (~/.cache/gpsjax/jax by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "gpsjax" / "jax"


def use_compilation_cache(path) -> Optional[str]:
    """Turn JAX's persistent compilation cache on in `path` (None: leave JAX's setting as it
    is), so a second run of a configuration loads its programs instead of compiling them.
    Returns the cache folder in use (None when off); results.json records it."""
    if path is not None:
        path = Path(path).expanduser()
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(f"cache_dir={str(path)!r}: cannot be created ({e})") from None
        jax.config.update("jax_compilation_cache_dir", str(path))
        # every program of a run is worth keeping: the iteration compiles in seconds
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return jax.config.jax_compilation_cache_dir


def device() -> str:
    """The device the programs run on, e.g. "cpu (1 device)", "NVIDIA H100 ... (gpu, 1 device)"."""
    d = jax.devices()
    kind, plat = d[0].device_kind, d[0].platform
    where = "" if kind.lower() == plat else f"{plat}, "
    return f"{kind} ({where}{len(d)} device{'s' if len(d) > 1 else ''})"
