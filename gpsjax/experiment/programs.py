"""The compiled programs of a run: init, iteration and evaluation of the pouring task's GPS,
vmapped over seeds (and split over devices), compiled ahead of time and cached per config."""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax import sharding as sh
from gpsjax.config import RigConfig, TaskConfig
from gpsjax.experiment import stored
from gpsjax.experiment.configs import validate
from gpsjax.gps import GPSConfig, make_gps
from gpsjax.tasks.pouring import make_pouring


@dataclasses.dataclass(frozen=True)
class Programs:
    """The compiled programs of one configuration and seed count K.

    init(keys: [K, 2] of seed_keys) -> GPSState [K, ...]; iteration(state) -> (state,
    metrics [K, ...]); evaluate(E) -> the compiled (params [K, ...], fills: [E],
    keys: [K, 2]) -> errors [K, E], compiled on first use per E. state_shape: the
    GPSState's ShapeDtypeStructs, with their shardings (to restore checkpoints);
    compile_s: init + iteration (wall seconds; they compile side by side). mesh: the
    seeds' `gpsjax.sharding` mesh, or None on one device; call :meth:`place` on inputs
    made outside these programs (keys). On one device the programs are `stored.Flat`
    programs, kept in `store` (`stored.default_store()`; None: not kept) under their `key`
    (the configs, the seed count and the chunk), so a rerun neither traces nor lowers them.
    chunk: the seeds run at a time (`seed_chunk`; None: all), the evaluation's too on one device.
    """

    init: Any
    iteration: Any
    evaluate_fn: Any
    state_shape: Any
    compile_s: float
    mesh: Any = None
    key: Any = None
    store: Optional[Path] = None
    chunk: Optional[int] = None
    _evaluate: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def place(self, tree):
        """tree ([K, ...] leaves) laid out as the programs expect: over the mesh, if any."""
        return tree if self.mesh is None else sh.shard_states(tree, self.mesh)

    def evaluate(self, E: int):
        """-> (compiled evaluation for E fills, its compile time (0 when cached))."""
        if E in self._evaluate:
            return self._evaluate[E], 0.0
        K = jax.tree.leaves(self.state_shape)[0].shape[0]
        key = self.state_shape.key
        fn = _evaluation(self.evaluate_fn, self.chunk if self.mesh is None else None)
        args = (self.state_shape.params, jax.ShapeDtypeStruct((E,), jnp.float64),
                _sds((K,) + key.shape[1:], key.dtype, self.mesh))
        if self.mesh is None:
            t0 = time.perf_counter()
            entry = stored.traced(self.store, (self.key, "evaluate", E), fn, *args)
            c, t = stored.Flat(entry), time.perf_counter() - t0
        else:  # the fills whole on every device, params, keys and errors split by seed
            split, whole = sh.seeds_sharding(self.mesh), sh.NamedSharding(self.mesh, sh.P())
            jitted = jax.jit(fn, in_shardings=(split, whole, split), out_shardings=split)
            c, t = _compiled(jitted, *args)
        self._evaluate[E] = c
        return c, t


def _evaluation(evaluate_fn, chunk):
    """(params [K, ...], fills [E], keys [K, 2]) -> errors [K, E]: evaluate_fn over the seeds,
    `chunk` at a time (gpsjax.sharding.over_seeds; None: all), the fills shared."""
    if chunk is None:
        return jax.vmap(evaluate_fn, in_axes=(0, None, 0))
    return lambda params, fills, keys: sh.over_seeds(lambda pk: evaluate_fn(pk[0], fills, pk[1]),
                                                     chunk)((params, keys))


def _sds(shape, dtype, mesh):
    """A ShapeDtypeStruct, split over the mesh's seeds axis when there is a mesh."""
    return jax.ShapeDtypeStruct(shape, dtype, sharding=None if mesh is None else sh.seeds_sharding(mesh))


def _compiled(jitted, *args):
    """AOT-compile the jitted function for args (arrays or ShapeDtypeStructs) -> (compiled, seconds)."""
    t0 = time.perf_counter()
    c = jitted.lower(*args).compile()
    return c, time.perf_counter() - t0


def seed_devices(seeds: int, devices: Optional[int] = None) -> int:
    """How many devices a run of `seeds` seeds spreads them over: `devices` (it must divide
    seeds and be at most len(jax.devices())), or by default the most devices that divide
    seeds (1 for a single seed). ValueError naming the bad value."""
    available = len(jax.devices())
    if devices is None:
        return max(d for d in range(1, available + 1) if seeds % d == 0)
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 1:
        raise ValueError(f"devices={devices!r}: must be an integer >= 1")
    if devices > available:
        raise ValueError(f"devices={devices}: JAX sees only {available} device(s) "
                         f"({jax.devices()[0].platform})")
    if seeds % devices:
        raise ValueError(f"devices={devices}: must divide seeds={seeds} (each device runs "
                         f"seeds / devices of them)")
    return int(devices)


def seed_chunk(seeds: int, devices: int, chunk: Optional[int]) -> Optional[int]:
    """The seeds a device vmaps at a time (gpsjax.sharding.over_seeds): None (all of its
    seeds) when chunk is None or at least seeds / devices; else chunk, which must divide
    seeds / devices. ValueError naming the bad value."""
    if chunk is None:
        return None
    per = seeds // devices
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"seed_chunk={chunk!r}: must be an integer >= 1 (seeds vmapped at a time)")
    if chunk >= per:
        return None
    if per % chunk:
        raise ValueError(f"seed_chunk={chunk}: must divide the {per} seeds of each device "
                         f"(seeds={seeds} over {devices} device(s))")
    return int(chunk)


def build_programs(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, seeds: int,
                   devices: Optional[int] = None, chunk: Optional[int] = None) -> Programs:
    """Compile init and iteration of make_gps, vmapped over `seeds`, on `devices` devices
    (:func:`seed_devices`; the seeds split over a `gpsjax.sharding` mesh of the first ones
    when more than 1), each device's seeds `chunk` at a time (:func:`seed_chunk`); cached by
    the (frozen, hashable) configs, the seed count, the device count and the chunk, so every
    run of a process with them reuses the programs."""
    validate(rig_cfg, task_cfg, gps_cfg, seeds=seeds)
    devices = seed_devices(seeds, devices)
    return _build_programs(rig_cfg, task_cfg, gps_cfg, int(seeds), devices, stored.default_store(),
                           seed_chunk(int(seeds), devices, chunk))


@functools.lru_cache(maxsize=8)
def _gps(rig_cfg, task_cfg, gps_cfg):
    """make_gps of the pouring task (nothing traced)."""
    return make_gps(make_pouring(rig_cfg, task_cfg, gps_cfg).problem, gps_cfg)


def _keys_shape(seeds: int, mesh=None):
    k = jax.eval_shape(lambda: jax.random.PRNGKey(0))
    return _sds((seeds,) + k.shape, k.dtype, mesh)


def _chunk_tag(chunk) -> tuple:
    """What a chunk adds to a program's key: nothing without one, so that the unchunked
    programs keep the keys they had before chunks existed."""
    return () if chunk is None else (("chunk", chunk),)


def _store_key(rig_cfg, task_cfg, gps_cfg, seeds: int, what: str, chunk=None) -> tuple:
    """A one-device init or iteration program's key in the store."""
    return (rig_cfg, task_cfg, gps_cfg, seeds, what) + _chunk_tag(chunk)


@functools.lru_cache(maxsize=8)
def _init_entry(rig_cfg, task_cfg, gps_cfg, seeds: int, store, chunk=None) -> stored.Entry:
    """The one-device init program, over seeds (`chunk` at a time), from the store or traced
    anew: its result's shape is the state's (what a checkpoint restores to, known before
    compiling)."""
    gps = _gps(rig_cfg, task_cfg, gps_cfg)
    return stored.traced(store, _store_key(rig_cfg, task_cfg, gps_cfg, seeds, "init", chunk),
                         sh.over_seeds(lambda key: gps.init(key), chunk), _keys_shape(seeds))


@functools.lru_cache(maxsize=8)
def _gps_functions(rig_cfg, task_cfg, gps_cfg, seeds: int, devices: int, chunk=None):
    """(mesh, traced vmapped init, jitted vmapped iteration, evaluate, keys' and state's
    ShapeDtypeStructs): nothing compiled."""
    mesh = sh.seed_mesh(jax.devices()[:devices]) if devices > 1 else None
    gps = _gps(rig_cfg, task_cfg, gps_cfg)
    iteration, evaluate = gps.iteration, gps.evaluate
    keys = _keys_shape(seeds, mesh)

    def gps_init(key):  # the key only: lam and eta start at their config values
        return gps.init(key)

    if mesh is None:
        vinit, viter = jax.jit(sh.over_seeds(gps_init, chunk)), jax.jit(sh.over_seeds(iteration, chunk))
    else:  # shard_map: every device runs the vmapped program on its own seeds
        vinit = sh.sharded_init(gps_init, mesh, chunk=chunk).jitted
        viter = sh.sharded_iteration(iteration, mesh, chunk=chunk).jitted
    vinit = vinit.trace(keys)  # traced once: its output is the state's shape, its .lower() the program
    state_shape = jax.tree.map(lambda a: _sds(a.shape, a.dtype, mesh), vinit.out_info)
    return mesh, vinit, viter, evaluate, keys, state_shape


def state_shape(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, seeds: int,
                devices: Optional[int] = None, chunk: Optional[int] = None):
    """The GPSState's ShapeDtypeStructs (with their shardings) of a run, without compiling:
    what a checkpoint must restore to (the same for any chunk; given, the run's own init is
    the one traced)."""
    devices = seed_devices(seeds, devices)
    chunk = seed_chunk(int(seeds), devices, chunk)
    if devices == 1:
        return stored.out_shape(_init_entry(rig_cfg, task_cfg, gps_cfg, int(seeds), stored.default_store(), chunk))
    return _gps_functions(rig_cfg, task_cfg, gps_cfg, int(seeds), devices, chunk)[-1]


class _Background:
    """fn(*args) on a daemon thread; .result() waits and returns it (or raises its error).

    Why: XLA compiles without holding the GIL, and the CPU's second core is mostly idle while
    a GPS program compiles or iterates (its ops are small), so a compile on a thread overlaps
    with tracing, another compile or the iterations. Daemon: an interrupted run exits without
    waiting for a compile it no longer needs."""

    def __init__(self, fn, *args):
        self._out, self._err = None, None
        self._thread = threading.Thread(target=self._run, args=(fn, args), daemon=True)
        self._thread.start()

    def _run(self, fn, args):
        try:
            self._out = fn(*args)
        except BaseException as e:  # re-raised in the caller's thread
            self._err = e

    def result(self):
        self._thread.join()
        if self._err is not None:
            raise self._err
        return self._out


@functools.lru_cache(maxsize=8)
def _build_programs(rig_cfg, task_cfg, gps_cfg, seeds: int, devices: int, store, chunk=None) -> Programs:
    if devices > 1:
        return _sharded_programs(rig_cfg, task_cfg, gps_cfg, seeds, devices, chunk)
    t0 = time.perf_counter()
    gps = _gps(rig_cfg, task_cfg, gps_cfg)
    init = _init_entry(rig_cfg, task_cfg, gps_cfg, seeds, store, chunk)
    state_shape = stored.out_shape(init)
    # the iteration is traced (or loaded) and compiled on a thread while init compiles here
    iteration = _Background(lambda: stored.Flat(stored.traced(
        store, _store_key(rig_cfg, task_cfg, gps_cfg, seeds, "iteration", chunk),
        sh.over_seeds(gps.iteration, chunk), state_shape)))
    init_c = stored.Flat(init)
    return Programs(init=init_c, iteration=iteration.result(), evaluate_fn=gps.evaluate,
                    state_shape=state_shape, compile_s=time.perf_counter() - t0,
                    key=(rig_cfg, task_cfg, gps_cfg, seeds) + _chunk_tag(chunk),
                    store=store, chunk=chunk)


def _sharded_programs(rig_cfg, task_cfg, gps_cfg, seeds: int, devices: int, chunk=None) -> Programs:
    """Over a mesh of devices: traced and lowered every run (not stored)."""
    mesh, vinit, viter, evaluate, keys, state_shape = _gps_functions(rig_cfg, task_cfg, gps_cfg,
                                                                     seeds, devices, chunk)
    # the iteration is traced, lowered and compiled on a thread while init compiles here:
    # the run's first compile takes about the longer of the two instead of their sum
    iteration = _Background(_compiled, viter, state_shape)
    t0 = time.perf_counter()
    init_c = vinit.lower().compile()
    iter_c, _ = iteration.result()
    return Programs(init=init_c, iteration=iter_c, evaluate_fn=evaluate, state_shape=state_shape,
                    compile_s=time.perf_counter() - t0, mesh=mesh)
