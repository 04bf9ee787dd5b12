"""The paper's experiment: GPS on the rig for many iterations, with results, figures and checkpoints.

The thin Python loop around the one jitted GPS iteration (``gpsjax.gps``), in parts:

- ``configs.py``: the ``--set`` overrides, the validation of a run, its config record;
- ``programs.py``: init, iteration and evaluation compiled ahead of time (timed apart
  from the run), vmapped over seeds and split over devices;
- ``stored.py``: those programs kept on disk with ``jax.export`` beside the compilation
  cache, so a rerun loads them instead of tracing and lowering them;
- ``loop.py``: ``run_loop(iteration, state, steps, progress_fn)`` and
  :func:`run_experiment` on it, whose results rows, checkpoints, results files and
  progress bar are callbacks of the loop;
- ``results.py``: the rows, the summary, versions and device;
- ``files.py``: results.json, errors.csv, the orbax checkpoints and the folder's lock;
- ``cli.py``: the typer command line (the only module here that imports typer; loaded
  on first use of ``gpsjax.experiment.app``).

Library use (tests, notebooks)::

    results = run_experiment(RigConfig(), TaskConfig(), GPSConfig(), iterations=40,
                             out="runs/pour")

Command line: ``python experiments/pour.py --help`` (the typer app ``app``).

Seeds. ``seeds=K, seed=s`` runs K independent GPS runs in one program,
``jax.jit(jax.vmap(iteration))``, whose keys are ``PRNGKey(s), ...,
PRNGKey(s + K - 1)``: seed k of a K-seed run is the run with ``seed=s + k``.
The single-seed run goes through the same vmapped code with K = 1. With several
devices the seeds are split over them (``gpsjax.sharding``, ``devices``).

Outputs in ``out``:

- ``results.json`` (rewritten atomically after every iteration)::

    {"config": {"rig": {...}, "task": {...}, "gps": {...}, "experiment": {...}},
     "fills_g": [N] the training conditions,
     "iterations": [{"iteration": i, "errors_g": [N] (K = 1) or [K][N],
                     "mean_abs_error_g", "max_abs_error_g", "std_error_g", "cost",
                     "wall_s", "diagnostics": {...} (means over seeds and conditions),
                     "diagnostics_per_seed": {...} ([K] lists: the same per seed)}, ...],
     "converged_iteration": int | null (K = 1) or [K] of them,
     "summary": {...}, "generalization": {...} | null,
     "timing": {"compile_s", "run_s"}, "device": str, "devices_used": int,
     "seed_chunk": int | null (seeds a device ran at a time; null: all),
     "checkpoint_every": int (checkpoints of every N-th iteration and the last),
     "versions": {...}, "status": "running" | "done" | "stopped",
     "stopped": null | {"iteration", "nonfinite", "seeds", "message"}}

  Strict JSON: a non-finite number is null, and each row carries "status" ("ok" or
  "nonfinite"), "nonfinite" (the names of the non-finite quantities, gpsjax.health)
  and "nonfinite_seeds". The file is rewritten after every iteration unless writing
  it would cost more than 5 % of the time since the last write (long runs), and
  always at the end.

  Iteration i is the noise-free policy rollout after i GPS iterations
  (numbered from 1; the initial PID controller has no row). errors_g are
  signed, poured - target (g). With K seeds the statistics of a row are over
  all K x N errors, ``cost`` is the mean over seeds of the mean pouring cost
  over conditions, and ``converged_iteration`` is a list with one entry per
  seed (the first i at which all of that seed's conditions are within
  10 g). ``summary`` adds what RESULTS.md reports (see :func:`summarize`);
  ``generalization`` the final policy on ``eval_fills`` fills drawn uniformly
  from [fill_min, fill_max] with a fixed seed (:data:`EVAL_FILL_SEED`), none
  a training condition. ``timing``: compile_s is the compile time of init,
  iteration and evaluation (the evaluation compiles on a thread beside the
  iterations, so compile_s + run_s can exceed the wall time); run_s their run
  time (the compiled calls only, not the checkpoints and files); both summed
  over resumed sessions.
- ``errors.csv``: one line per iteration and seed: ``iteration, seed, e_0 .. e_{N-1}``
  (seed is the seed's value, s + k).
- ``fig3a_errors.png``, ``fig3b_mean_std.png`` (``gpsjax.plots``), at the end.
- ``checkpoints/``: an orbax ``CheckpointManager``: after every iteration the
  GPS state (leading seed axis) and the result rows so far;
  ``checkpoints/experiment_config.json`` the config it belongs to.
  ``resume=True`` continues from the latest checkpoint, and ends with the same
  results as an uninterrupted run (the state carries its keys). A checkpoint that
  fails to restore is reported by its path and moved to ``checkpoints_damaged/``;
  the run falls back to the newest intact one.
- ``run.lock``: held (flock) by the run writing to out, with its PID and host; see
  :class:`RunLock`. Removed at the end.

Health: an iteration whose health check (gpsjax.health) finds NaN or inf stops the
run with :class:`NonFiniteError` before it is checkpointed (``stop_on_nonfinite``;
the CLI's ``--keep-going`` turns that off).
"""

from gpsjax.experiment.configs import (EVAL_FILL_SEED, EVAL_KEY_SEED, MANY_SEEDS, MAX_EVAL_FILLS, MAX_ITERATIONS,
                                       MAX_SEED, apply_overrides, check_memory, config_to_json, eval_fill_values,
                                       experiment_config, memory_estimate, seed_keys, upgrade_config,
                                       validate)
from gpsjax.experiment.files import (CONFIG_FILE, DAMAGED_DIR, LOCK_FILE, RunLock, _diff, _manager, _restore,
                                     _save, check_out, checkpoint_steps, errors_csv, write_json, write_outputs)
from gpsjax.experiment.loop import NonFiniteError, callbacks, progress_bar, run_experiment, run_loop
from gpsjax.experiment.programs import Programs, build_programs, seed_devices, state_shape
from gpsjax.experiment.results import (device, errors_array, finite_or_none, iteration_row, mean_interval,
                                       robustness, t975, summarize, use_compilation_cache, versions, default_cache_dir)
from gpsjax.tasks.pouring import TOLERANCE_G


def __getattr__(name):
    if name in ("app", "main", "_bad"):  # the command line: typer is loaded only here
        from gpsjax.experiment import cli

        return getattr(cli, name)
    raise AttributeError(f"module 'gpsjax.experiment' has no attribute {name!r}")
