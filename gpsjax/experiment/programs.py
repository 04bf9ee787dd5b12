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
    made outside these programs (keys). Each device runs the one-device programs of its
    seeds (`stored.Flat` programs on one device, their exported programs inside a shard_map
    over the mesh), kept in `store` (`stored.default_store()`; None: not kept) under their
    `key` (the configs, one device's seed count and the chunk), so a rerun traces none of
    them. chunk: the seeds a device runs at a time (`seed_chunk`; None: all), also in the
    evaluation.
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
        t0 = time.perf_counter()
        devices = 1 if self.mesh is None else self.mesh.size
        fills = jax.ShapeDtypeStruct((E,), jnp.float64)
        local = _local_shape((self.state_shape.params, self.state_shape.key), devices)
        # one device's evaluation of its seeds (`key`: the configs, its seed count, the chunk)
        entry = stored.traced(self.store, (self.key, "evaluate", E), _evaluation(self.evaluate_fn, self.chunk),
                              local[0], fills, local[1])
        # over a mesh: the fills whole on every device, params, keys and errors split by seed
        c = _compiled(entry, self.mesh, self.state_shape.params, fills, self.state_shape.key,
                      in_specs=(sh.P(sh.SEEDS), sh.P(), sh.P(sh.SEEDS)))
        self._evaluate[E] = c
        return c, time.perf_counter() - t0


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


def _compiled(entry: stored.Entry, mesh, *args, in_specs=(sh.P(sh.SEEDS),)):
    """A one-device program ready to run: stored.Flat without a mesh; over the mesh, its
    exported program on every device (sharding.on_mesh) compiled for args, the run's
    ShapeDtypeStructs."""
    if mesh is None:
        return stored.Flat(entry)
    return sh.on_mesh(stored.function(entry), mesh, in_specs=in_specs).lower(*args).compile()


def _local_shape(tree, devices: int):
    """tree's ShapeDtypeStructs [S, ...] -> one device's [S / devices, ...] (no sharding)."""
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct((a.shape[0] // devices,) + a.shape[1:], a.dtype), tree)


def _over_mesh(tree, mesh):
    """One device's ShapeDtypeStructs [S / D, ...] -> the run's [S, ...], split over the mesh."""
    return jax.tree.map(lambda a: _sds((a.shape[0] * mesh.size,) + a.shape[1:], a.dtype, mesh), tree)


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


def _iteration_entry(rig_cfg, task_cfg, gps_cfg, seeds: int, store, state_shape, chunk=None) -> stored.Entry:
    """The one-device iteration program over seeds (`chunk` at a time) from state_shape (its
    init's result), from the store or traced anew."""
    gps = _gps(rig_cfg, task_cfg, gps_cfg)
    return stored.traced(store, _store_key(rig_cfg, task_cfg, gps_cfg, seeds, "iteration", chunk),
                         sh.over_seeds(gps.iteration, chunk), state_shape)


def state_shape(rig_cfg: RigConfig, task_cfg: TaskConfig, gps_cfg: GPSConfig, seeds: int,
                devices: Optional[int] = None, chunk: Optional[int] = None):
    """The GPSState's ShapeDtypeStructs (with their shardings) of a run, without compiling:
    what a checkpoint must restore to (the same for any chunk; given, the run's own init is
    the one traced)."""
    devices = seed_devices(seeds, devices)
    chunk = seed_chunk(int(seeds), devices, chunk)
    local = stored.out_shape(_init_entry(rig_cfg, task_cfg, gps_cfg, int(seeds) // devices,
                                         stored.default_store(), chunk))
    return local if devices == 1 else _over_mesh(local, sh.seed_mesh(jax.devices()[:devices]))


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
    """On `devices` devices, each runs the one-device programs of its seeds // devices seeds
    (stored.Flat on one device; over a mesh, their exported programs inside a shard_map),
    so every device count keeps them in the store and a rerun traces none of them."""
    t0 = time.perf_counter()
    gps = _gps(rig_cfg, task_cfg, gps_cfg)
    per = seeds // devices
    init = _init_entry(rig_cfg, task_cfg, gps_cfg, per, store, chunk)
    local = stored.out_shape(init)
    mesh = sh.seed_mesh(jax.devices()[:devices]) if devices > 1 else None
    state_shape = local if mesh is None else _over_mesh(local, mesh)
    # the iteration is traced (or loaded) and compiled on a thread while init compiles here
    iteration = _Background(lambda: _compiled(
        _iteration_entry(rig_cfg, task_cfg, gps_cfg, per, store, local, chunk), mesh, state_shape))
    init_c = _compiled(init, mesh, _keys_shape(seeds, mesh))
    return Programs(init=init_c, iteration=iteration.result(), evaluate_fn=gps.evaluate,
                    state_shape=state_shape, compile_s=time.perf_counter() - t0, mesh=mesh,
                    key=(rig_cfg, task_cfg, gps_cfg, per) + _chunk_tag(chunk), store=store, chunk=chunk)
