"""The run loop and the experiment on it.

``run_loop(iteration, state, steps, progress_fn)`` is the thin Python loop around the one
jitted GPS iteration (brax's pattern): after every iteration it calls
``progress_fn(i, state, metrics, wall_s)``. :func:`run_experiment` puts its results rows,
its checkpoints, its results files and the progress bar on it as callbacks
(:func:`callbacks`); ``experiments/sweep_gps.py`` runs the same loop with its own.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax import health
from gpsjax import sharding as sh
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.experiment.configs import (EVAL_KEY_SEED, eval_fill_values, experiment_config, seed_keys,
                                       validate)
from gpsjax.experiment.files import (CONFIG_FILE, RunLock, _check_resumable, _manager, _missing_dirs,
                                     _move_damaged, _remove_empty, _restore_intact, _save,
                                     _stale_temporaries, check_out, checkpoint_steps, write_json,
                                     write_outputs)
from gpsjax.experiment.programs import (_Background, _build_programs, build_programs, seed_chunk, seed_devices,
                                        state_shape)
from gpsjax.experiment.results import (device, finite_or_none, iteration_row, summarize,
                                       use_compilation_cache, versions)
from gpsjax.gps import GPSConfig
from gpsjax.tasks.pouring import TOLERANCE_G


def run_loop(iteration: Callable, state, steps: Iterable[int], progress_fn: Optional[Callable] = None):
    """For i in steps: ``state, metrics = iteration(state)``, then ``progress_fn(i, state,
    metrics, wall_s)`` (wall_s: the iteration's time, metrics on the host when iteration
    puts them there). A progress_fn that raises stops the loop. -> the last state."""
    for i in steps:
        t0 = time.perf_counter()
        new_state, metrics = iteration(state)
        wall = time.perf_counter() - t0
        if progress_fn is not None:
            progress_fn(i, new_state, metrics, wall)
        state = new_state
    return state


def callbacks(*fns: Callable) -> Callable:
    """One progress_fn calling each of fns in turn (None skipped)."""
    fns = [f for f in fns if f is not None]

    def progress_fn(i, state, metrics, wall_s):
        for f in fns:
            f(i, state, metrics, wall_s)

    return progress_fn


def progress_bar(total: int, initial: int, first_line: str):
    """The CLI's bar as a progress_fn (tqdm, imported here: the library does not load it
    otherwise), showing the mean and max |error| of the results row; .write and .close."""
    from tqdm.auto import tqdm

    bar = tqdm(total=total, initial=initial, desc="GPS", unit="it", dynamic_ncols=True)
    bar.write(first_line)

    def show(row: dict):
        post = {k: f"{row[k]:.1f}g" if row[k] is not None else "nan"
                for k in ("mean_abs_error_g", "max_abs_error_g")}
        bar.set_postfix(mean=post["mean_abs_error_g"], max=post["max_abs_error_g"])
        bar.update(1)

    return bar, show


class NonFiniteError(RuntimeError):
    """The health check found non-finite values in an iteration (see gpsjax.health).

    iteration: the bad iteration; nonfinite: the quantities' names, the first where the
    NaN entered; seeds: the seed values affected; checkpoint: the latest checkpointed
    iteration (the state before the bad one), or None."""

    def __init__(self, message, iteration, nonfinite, seeds, checkpoint):
        super().__init__(message)
        self.iteration, self.nonfinite, self.seeds, self.checkpoint = iteration, nonfinite, seeds, checkpoint


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _checked(rig_cfg, task_cfg, gps_cfg, o: dict):
    """Every check of run_experiment's arguments o -> (out, config, devices); ValueError."""
    validate(rig_cfg, task_cfg, gps_cfg, iterations=o["iterations"], seeds=o["seeds"], seed=o["seed"],
             eval_fills=o["eval_fills"])
    for name in ("max_to_keep", "checkpoint_every"):
        m = o[name]
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"{name}={m!r}: must be an integer >= 1")
    if o["resume"] and o["overwrite"]:
        raise ValueError("resume and overwrite exclude each other")
    if not isinstance(o["stop_on_nonfinite"], bool):
        raise ValueError(f"stop_on_nonfinite={o['stop_on_nonfinite']!r}: must be true or false")
    out = check_out(o["out"])
    config = experiment_config(rig_cfg, task_cfg, gps_cfg, iterations=o["iterations"], seeds=o["seeds"],
                               seed=o["seed"], eval_fills=o["eval_fills"])
    devices = seed_devices(o["seeds"], o["devices"])
    o["seed_chunk"] = seed_chunk(o["seeds"], devices, o["seed_chunk"])  # as the programs use it
    return out, config, devices


def _locked(out: Path, made: list[Path]) -> tuple[RunLock, Optional[str]]:
    """out made and its lock taken -> (lock, note); the folders made are removed on failure."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        lock = RunLock(out)
        return lock, lock.acquire()
    except BaseException as e:
        _remove_empty(made)
        if isinstance(e, OSError):
            raise ValueError(f"out={str(out)!r}: cannot be written ({e})") from None
        raise


class _Run:
    """One run's folder and its bookkeeping: what was there before (to leave it as found
    when the run fails before its first checkpoint), the checkpoints and the results."""

    def __init__(self, out: Path, config: dict, log):
        self.out, self.config, self.log = out, config, log
        self.ckpt_dir = out / "checkpoints"
        self.found = {p: p.exists() for p in (self.ckpt_dir, self.ckpt_dir / CONFIG_FILE,
                                              out / "results.json", out / "errors.csv")}
        self.steps, self.checkpointed = [], False

    def resumed(self, cfgs, o: dict, devices: int):
        """The checkpoint to resume from -> (start, state, history, damaged); (0, None, None,
        []) for a fresh run. Restored before the compile: a damaged checkpoint shows at once."""
        self.steps = [] if o["overwrite"] else _check_resumable(self.out, self.config, o["iterations"],
                                                                o["resume"])
        if not self.steps:
            return 0, None, None, []
        shape = state_shape(*cfgs, o["seeds"], devices, o["seed_chunk"])
        return _restore_intact(self.ckpt_dir, self.steps, shape, self.log)

    def open_checkpoints(self, overwrite: bool, damaged, max_to_keep: int, prewritten: bool):
        """Clear what a killed run left, move the damaged checkpoints aside -> the manager."""
        for p in _stale_temporaries(self.out):
            p.unlink(missing_ok=True)
        if overwrite and self.ckpt_dir.exists():
            shutil.rmtree(self.ckpt_dir)
        _move_damaged(self.out, damaged)
        mngr = _manager(self.ckpt_dir, max_to_keep)
        if not prewritten or overwrite:
            write_json(self.ckpt_dir / CONFIG_FILE, self.config)
        return mngr

    def undo(self, e: BaseException) -> None:
        """A run that failed before its first checkpoint leaves the folder as it was found."""
        if self.checkpointed or self.steps:
            return
        ckpt, found = self.ckpt_dir, self.found
        if not found[ckpt] and ckpt.exists():
            shutil.rmtree(ckpt, ignore_errors=True)
        elif not found[ckpt / CONFIG_FILE]:
            (ckpt / CONFIG_FILE).unlink(missing_ok=True)
        if not isinstance(e, NonFiniteError):  # a stopped run keeps its record
            for p in (self.out / "results.json", self.out / "errors.csv"):
                if not found[p]:
                    p.unlink(missing_ok=True)
        for p in _stale_temporaries(self.out):
            p.unlink(missing_ok=True)


class _Recorder:
    """The results dict of a run and the callbacks that fill it, in the order they run after
    every iteration: record (the results row; the stop at a non-finite iteration, before it
    is checkpointed), checkpoint, write (results.json and errors.csv)."""

    def __init__(self, run: _Run, results: dict, mngr, seed: int, stop: bool, note: Callable,
                 every: int, final: int, start: int):
        self.run, self.results, self.mngr, self.seed, self.stop, self.note = run, results, mngr, seed, stop, note
        self.every, self.final = every, final  # checkpointed: every every-th iteration and the final one
        self.latest = start or None  # the latest checkpointed iteration
        self.rows, self.timing = results["iterations"], results["timing"]
        # results.json is rewritten after every iteration, unless writing it costs more than
        # 5 % of the time since the last write (a long run's file grows); always at the end
        self.last_write, self.write_cost = -math.inf, 0.0

    def refresh(self) -> None:
        self.results["summary"] = summarize(self.results)
        self.results["converged_iteration"] = self.results["summary"]["converged_iteration"]

    def record(self, i, state, metrics, wall_s) -> None:
        self.timing["run_s"] += wall_s
        row = iteration_row(i, metrics, wall_s, self.seed)
        self.rows.append(row)
        if not row["nonfinite"]:
            return
        msg = _nonfinite_message(row, self.latest, self.run.out, self.stop)
        if not self.stop:
            self.note(msg)
            return
        self.results["status"] = "stopped"
        self.results["stopped"] = {"iteration": i, "nonfinite": row["nonfinite"],
                                   "seeds": row["nonfinite_seeds"], "message": msg}
        self.refresh()
        write_outputs(self.run.out, self.results)
        raise NonFiniteError(msg, i, row["nonfinite"], row["nonfinite_seeds"], self.latest)

    def checkpoint(self, i, state, metrics, wall_s) -> None:
        if i % self.every and i != self.final:
            return
        _save(self.mngr, i, state, {"rows": self.rows, "timing": self.timing})
        self.run.checkpointed, self.latest = True, i

    def write(self, i, state, metrics, wall_s) -> None:
        self.refresh()
        if time.perf_counter() - self.last_write >= 20 * self.write_cost:
            t_w = time.perf_counter()
            write_outputs(self.run.out, self.results)
            self.last_write = time.perf_counter()
            self.write_cost = self.last_write - t_w


def _generalization(progs, evaluate, params, task_cfg: TaskConfig, eval_fills: int, seed: int,
                    seeds: int, timing: dict, log) -> dict:
    """The final policy on eval_fills fills (eval_fill_values), one key per seed -> the
    "generalization" entry of results.json. evaluate: _compile's background compile."""
    evaluate, t_eval = evaluate.result()
    timing["compile_s"] += t_eval  # (compiled beside the iterations: their wall time holds it)
    fills = eval_fill_values(task_cfg, eval_fills)
    ekeys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(EVAL_KEY_SEED), seed + k)
                       for k in range(seeds)])
    t0 = time.perf_counter()
    err = np.asarray(sh.gather(evaluate(params, jnp.asarray(fills), progs.place(ekeys))), np.float64)
    timing["run_s"] += time.perf_counter() - t0
    ok = bool(np.all(np.isfinite(err)))
    if not ok:
        log("generalization: the final policy's errors are not finite (null in results.json)")
    with np.errstate(invalid="ignore"):
        return finite_or_none({
            "fills_g": fills.tolist(),
            "errors_g": (err[0] if seeds == 1 else err).tolist(),
            "mean_abs_error_g": float(np.mean(np.abs(err))),
            "max_abs_error_g": float(np.max(np.abs(err))),
            "std_error_g": float(np.std(err)),
            "within_tolerance": float(np.mean(np.abs(err) <= TOLERANCE_G)),
            "status": "ok" if ok else "nonfinite",
        })


def _compile(cfgs, seeds: int, devices: int, eval_fills: int, chunk=None):
    """-> (programs, the evaluation's compile or None, compile seconds: 0 when cached in the
    process). The evaluation compiles on a thread beside the iterations (it is needed only
    at the end): its .result() is (compiled evaluation, its compile seconds)."""
    misses = _build_programs.cache_info().misses
    progs = build_programs(*cfgs, seeds, devices, chunk)
    compile_s = progs.compile_s if _build_programs.cache_info().misses > misses else 0.0
    evaluate = _Background(progs.evaluate, eval_fills) if eval_fills else None
    return progs, evaluate, compile_s


def _start(progs, run: _Run, o: dict, devices: int, resumed, compile_s: float, code: dict) -> tuple:
    """The state to start from and the results dict so far (code: its versions) -> (start, state, results)."""
    start, state, hist, _ = resumed
    if run.steps:
        rows, timing = hist["rows"], hist["timing"]
        timing["compile_s"] += compile_s
    else:
        t0 = time.perf_counter()
        state = jax.block_until_ready(progs.init(progs.place(seed_keys(o["seed"], o["seeds"]))))
        rows, timing = [], {"compile_s": compile_s, "run_s": time.perf_counter() - t0}
        start = 0
    results = {"config": run.config, "fills_g": o["task_cfg"].fills.tolist(), "iterations": rows,
               "converged_iteration": None, "summary": None, "generalization": None,
               "timing": timing, "device": device(), "devices_used": devices, "seed_chunk": o["seed_chunk"],
               "checkpoint_every": o["checkpoint_every"],
               "versions": code, "compilation_cache": use_compilation_cache(None),
               "status": "running", "stopped": None}
    return start, state, results


def _execute(run: _Run, cfgs, o: dict, devices: int) -> dict:
    """The run, once out is locked: resume or start, compile, iterate, evaluate, write."""
    code = versions()  # before the compile: a commit made during it is not the code that runs
    resumed = run.resumed(cfgs, o, devices)
    # A folder without checkpoints gets its config now: a run killed from here on
    # leaves at most this file (and the lock), which a plain rerun accepts.
    prewritten = not checkpoint_steps(run.ckpt_dir)
    if prewritten:
        run.ckpt_dir.mkdir(exist_ok=True)
        write_json(run.ckpt_dir / CONFIG_FILE, run.config)
    progs, evaluate, compile_s = _compile(cfgs, o["seeds"], devices, o["eval_fills"], o["seed_chunk"])
    # Nothing but the lock (and the config of a folder without checkpoints) has been written up to here.
    mngr = run.open_checkpoints(o["overwrite"], resumed[3], o["max_to_keep"], prewritten)
    start, state, results = _start(progs, run, o, devices, resumed, compile_s, code)
    bar, show = None, None
    if o["progress"]:
        bar, show = progress_bar(o["iterations"], start, f"compiled in {compile_s:.1f} s"
                                 + (" (cached in this process)" if not compile_s else "")
                                 + (f"; resuming after iteration {start}" if start else ""))
    rec = _Recorder(run, results, mngr, o["seed"], o["stop_on_nonfinite"], bar.write if bar else run.log,
                    o["checkpoint_every"], o["iterations"], start)
    shown = (lambda i, s, m, w: show(rec.rows[-1])) if show else None
    gathered = lambda s: (lambda new, m: (new, sh.gather(m)))(*progs.iteration(s))
    try:
        state = run_loop(gathered, state, range(start + 1, o["iterations"] + 1),
                         callbacks(rec.record, rec.checkpoint, rec.write, shown, o["progress_fn"]))
    finally:
        if bar is not None:
            bar.close()
        mngr.wait_until_finished()
        mngr.close()
    rec.refresh()
    if o["eval_fills"]:
        results["generalization"] = _generalization(progs, evaluate, state.params, o["task_cfg"],
                                                    o["eval_fills"], o["seed"], o["seeds"],
                                                    results["timing"], run.log)
    results["status"] = "done"
    write_outputs(run.out, results)
    if o["figures"]:
        from gpsjax import plots

        plots.save_figure3(results, run.out)
    return results


def run_experiment(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, *,
                   iterations: int = 40, seeds: int = 1, seed: int = 0, out="runs/pour",
                   resume: bool = False, overwrite: bool = False, eval_fills: int = 50,
                   progress: bool = True, figures: bool = True, max_to_keep: int = 3, checkpoint_every: int = 1,
                   devices: Optional[int] = None, stop_on_nonfinite: bool = True,
                   log=_log, progress_fn: Optional[Callable] = None, seed_chunk: Optional[int] = None) -> dict:
    """Run GPS for `iterations` iterations on `seeds` seeds (seed, ..., seed + seeds - 1)
    and return the results dict (the content of out/results.json, see gpsjax.experiment).

    Everything is validated (ValueError) before anything is written to out; then the run
    takes out's lock (:class:`RunLock`; ValueError when another run holds it), checks and
    restores the checkpoint to resume from, compiles, and writes. A run that fails before
    its first checkpoint leaves out as it found it.
    resume: continue from the latest intact checkpoint in out/checkpoints (from scratch if
    none; a damaged one is reported and moved to out/checkpoints_damaged);
    overwrite: delete out's checkpoints first (otherwise existing ones are refused).
    eval_fills: fills of the generalization test (0: none). figures: write Figure 3.
    progress: the progress bar (tqdm). checkpoint_every: save every N-th iteration and the last
    (a resume recomputes the rest alike; 1,024 seeds' state is about 0.8 GB). devices: how
    many devices the seeds are split over (see seed_devices; default the most that divide
    seeds); the results equal the one-device run's up to rounding. seed_chunk: seeds a device
    runs at a time (for more than fit in its memory; see programs.seed_chunk); likewise.
    stop_on_nonfinite: stop with :class:`NonFiniteError` at the first iteration whose
    health check finds a non-finite quantity (gpsjax.health), without checkpointing it;
    False: record it and go on. log: where notes go (stderr). progress_fn(i, state,
    metrics, wall_s): called after every iteration, after the run's own callbacks.
    """
    o = dict(iterations=iterations, seeds=seeds, seed=seed, out=out, resume=resume, overwrite=overwrite,
             eval_fills=eval_fills, progress=progress, figures=figures, max_to_keep=max_to_keep,
             checkpoint_every=checkpoint_every,
             devices=devices, stop_on_nonfinite=stop_on_nonfinite, progress_fn=progress_fn,
             task_cfg=task_cfg, seed_chunk=seed_chunk)
    out, config, devices = _checked(rig_cfg, task_cfg, gps_cfg, o)
    # Every check has passed. From here the run holds out's lock.
    made = _missing_dirs(out)
    lock, note = _locked(out, made)
    run = _Run(out, config, log)
    try:
        if note:
            log(note)
        return _execute(run, (rig_cfg, task_cfg, gps_cfg), o, devices)
    except BaseException as e:
        run.undo(e)
        raise
    finally:
        lock.release()
        if not run.checkpointed:
            _remove_empty(made)


def _nonfinite_message(row: dict, checkpoint: Optional[int], out: Path, stop: bool) -> str:
    first = row["nonfinite"][0]
    others = row["nonfinite"][1:]
    seeds = row["nonfinite_seeds"]
    msg = (f"iteration {row['iteration']}: non-finite {first}: {health.DESCRIPTIONS[first]} holds NaN "
           f"or inf (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})"
           + (f"; also non-finite: {', '.join(others)}" if others else "")
           + f"; status {row['diagnostics'].get('dynamics_status_max')} of the dynamics fit, "
             f"{row['diagnostics'].get('policy_fit_status_max')} of the policy fit, "
             f"{row['diagnostics'].get('ilqg_status_max')} of iLQG.")
    if not stop:
        return msg + " Going on (--keep-going)."
    where = (f"the latest checkpoint is iteration {checkpoint}, the state before it"
             if checkpoint else "no checkpoint was written")
    return (msg + f" Stopped: {where}; results.json in {str(out)!r} records the iteration. "
            f"Pass --keep-going to run through non-finite iterations.")
