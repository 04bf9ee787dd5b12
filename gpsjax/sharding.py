"""Spread GPS seeds over every device JAX sees (and over hosts), with JAX's own SPMD machinery.

The seeds of a sweep are independent GPS runs: ``jax.vmap(init)`` and
``jax.vmap(iteration)`` (gpsjax.gps) batch them on one device, and here that
leading ``[S]`` axis is laid out over a 1-D `Mesh` with axis ``"seeds"``, so
each device holds and computes ``S / D`` of them. No ``pmap``: either

* ``method="shard_map"`` (the default): ``jax.jit(shard_map(jax.vmap(fn)))``.
  Every device runs the vmapped program on its own seeds with no collective
  at all; in particular the batched while loops (the head's Newton steps, the
  rounds of iLQG's retries on the lanes that need them) stop when the device's
  own seeds are done, not when all seeds are; or
* ``method="jit"``: ``jax.jit(jax.vmap(fn))`` with ``NamedSharding`` in/out
  shardings, left to XLA's SPMD partitioner (which must all-reduce each
  batched loop's predicate over the devices, and gathers the lanes that
  iLQG retries from all of them).

Both give the seeds the same numbers as the unsharded ``jax.vmap`` (up to
rounding: XLA may fuse a batch of S / D differently from one of S).

On one device or each, :func:`over_seeds` can run the seeds `chunk` at a time
(``lax.map``) instead of all at once, for more seeds than fit in a device's memory.
:func:`on_mesh` runs a function that is already over one device's seeds (the experiment
runner's stored one-device programs) on every device of the mesh.

Several hosts: call :func:`initialize_distributed` first on every process;
``jax.devices()`` then lists all hosts' devices, :func:`seed_mesh` spans them,
and :func:`gather` brings sharded results to every host's NumPy.

    mesh = seed_mesh()                                   # all devices
    init_s = sharded_init(init, mesh)                    # keys: [S, ...] -> states [S, ...]
    step_s = sharded_iteration(iteration, mesh)          # states -> (states, metrics)
    states = init_s(jax.random.split(key, S))            # S divisible by mesh.size
    states, metrics = step_s(states)
    errors = gather(metrics)["errors_g"]                 # np.ndarray [S, N]
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

SEEDS = "seeds"
METHODS = ("shard_map", "jit")


def seed_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis "seeds" over devices (default: all of jax.devices(), every host's)."""
    devices = jax.devices() if devices is None else list(devices)
    if len(devices) < 1:
        raise ValueError(f"devices={devices!r}: need at least one device")
    if len(set(devices)) != len(devices):
        raise ValueError(f"devices={devices!r}: a device is listed twice")
    return Mesh(np.asarray(devices, dtype=object), (SEEDS,))


def _check_mesh(mesh) -> None:
    if not isinstance(mesh, Mesh) or SEEDS not in mesh.axis_names:
        raise ValueError(f"mesh={mesh!r}: need a jax.sharding.Mesh with an axis {SEEDS!r} (seed_mesh)")
    if len(mesh.axis_names) != 1:
        raise ValueError(f"mesh.axis_names={mesh.axis_names!r}: only the 1-D {SEEDS!r} mesh is supported")


def num_seeds(tree) -> int:
    """S, the leading axis shared by every non-scalar leaf of tree; ValueError if they disagree."""
    sizes = {np.shape(x)[0] for x in jax.tree.leaves(tree) if np.ndim(x) >= 1}
    if len(sizes) != 1:
        raise ValueError(f"leading axes {sorted(sizes)!r}: every batched leaf must share one "
                         f"seeds axis [S, ...]" if sizes else "no leaf with a leading seeds axis")
    return sizes.pop()


def _check_divisible(S: int, mesh: Mesh) -> None:
    D = mesh.shape[SEEDS]
    if S % D:
        raise ValueError(f"num_seeds={S} is not divisible by the {D} devices of the mesh's "
                         f"{SEEDS!r} axis: use a multiple of {D} seeds")


def seeds_sharding(mesh: Mesh) -> NamedSharding:
    """The leading axis over the mesh's "seeds" axis, the rest of each leaf whole on its device."""
    _check_mesh(mesh)
    return NamedSharding(mesh, P(SEEDS))


def shard_states(states, mesh: Mesh):
    """Lay every leaf of states ([S, ...]) out over the devices: seeds split, scalars replicated.

    Works for host (NumPy) and device values, on one host or several (where each
    process must pass the same global values).
    """
    _check_mesh(mesh)
    _check_divisible(num_seeds(states), mesh)
    split, whole = NamedSharding(mesh, P(SEEDS)), NamedSharding(mesh, P())

    def put(x):
        sharding = split if np.ndim(x) >= 1 else whole
        if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(sharding, x.ndim):
            return x
        if jax.process_count() == 1:
            return jax.device_put(x, sharding)
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = np.asarray(jax.random.key_data(x))
            impl = jax.random.key_impl(x)
            arr = jax.make_array_from_callback(data.shape, sharding, lambda i: data[i])
            return jax.random.wrap_key_data(arr, impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda i: host[i])

    return jax.tree.map(put, states)


def over_seeds(fn: Callable, chunk: int | None = None) -> Callable:
    """fn of one seed's pytree -> fn over a leading [S] seeds axis: ``jax.vmap(fn)`` when
    chunk is None or S, else ``lax.map(fn, x, batch_size=chunk)``: vmapped over `chunk` seeds
    at a time in a sequential loop of S / chunk steps (chunk must divide S). The chunks bound
    the memory by `chunk` seeds' temporaries instead of S seeds' (a GPS iteration of 4,096
    seeds at once needs more than a 141 GB GPU); the results are vmap's up to rounding (XLA
    may fuse a batch of `chunk` differently from one of S). Why chunk | S: with a remainder,
    lax.map adds a second, vmapped program for it, and on XLA:CPU (jax 0.10.2) a GPS
    iteration of 3 seeds in chunks of 2 hung with the CPU idle."""
    if chunk is None:
        return jax.vmap(fn)
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk={chunk!r}: must be None or an integer >= 1 (seeds per chunk)")

    def chunked(x):
        S = num_seeds(x)
        if S % chunk:
            raise ValueError(f"chunk={chunk}: must divide the {S} seeds")
        return jax.vmap(fn)(x) if chunk == S else jax.lax.map(fn, x, batch_size=int(chunk))

    return chunked


def _shard(fn: Callable, mesh: Mesh, method: str, donate: bool, chunk: int | None = None) -> Callable:
    """jit of over_seeds(fn, chunk) (one argument, a pytree [S, ...]) with its seeds axis
    over the mesh (chunk: seeds at a time on each device)."""
    _check_mesh(mesh)
    if method not in METHODS:
        raise ValueError(f"method={method!r}: must be one of {METHODS}")
    if method == "jit" and chunk is not None:  # a scan over a partitioned axis: not here
        raise ValueError(f"chunk={chunk!r}: only with method='shard_map' (each device's own seeds)")
    batched = over_seeds(fn, chunk)
    if method == "shard_map":
        jitted = on_mesh(batched, mesh, donate=donate)
    else:
        s = NamedSharding(mesh, P(SEEDS))
        jitted = jax.jit(batched, in_shardings=(s,), out_shardings=s, donate_argnums=(0,) if donate else ())

    def call(x):
        return jitted(shard_states(x, mesh))

    call.jitted = jitted  # .lower(...) / .trace(...) for cost analysis
    call.mesh = mesh
    return call


def on_mesh(batched: Callable, mesh: Mesh, *, in_specs=(P(SEEDS),), donate: bool = False):
    """``jax.jit(shard_map(batched))``: batched, a function of pytrees of [S / D, ...] leaves
    (one device's seeds) returning such leaves, run on every device of the mesh on its own
    seeds; in_specs: one spec (or prefix tree) per argument (default: one argument, split by
    seed). donate: the first argument's buffers (as sharded_iteration's)."""
    _check_mesh(mesh)
    # every output carries the [S] axis, so P(SEEDS) fits every leaf. check_vma off: MJX's
    # solver has lax.cond branches with a constant output (invariant vs varying).
    body = jax.shard_map(batched, mesh=mesh, in_specs=in_specs, out_specs=P(SEEDS), check_vma=False)
    return jax.jit(body, donate_argnums=(0,) if donate else ())


def sharded_init(init: Callable, mesh: Mesh, *, method: str = "shard_map",
                 chunk: int | None = None) -> Callable:
    """keys: [S, ...] -> GPSState with every leaf [S, ...], sharded over the "seeds" axis.

    init: gpsjax.gps's ``init(key) -> GPSState`` (any function of one key).
    S must be divisible by the mesh's device count (ValueError naming both).
    chunk: seeds vmapped at a time on each device (:func:`over_seeds`; None: all of its seeds).
    """
    return _shard(init, mesh, method, donate=False, chunk=chunk)


def sharded_iteration(iteration: Callable, mesh: Mesh, *, method: str = "shard_map",
                      donate: bool = False, chunk: int | None = None) -> Callable:
    """states [S, ...] -> (states [S, ...], metrics [S, ...]), seeds sharded over the mesh.

    iteration: gpsjax.gps's ``iteration(state) -> (state, metrics)`` of one seed.
    donate: let XLA reuse the input states' buffers (the caller must not use them again).
    Inputs not yet laid out on the mesh are moved there (shard_states does it once, up front).
    chunk: as in :func:`sharded_init`.
    """
    return _shard(iteration, mesh, method, donate, chunk)


def gather(tree) -> Any:
    """Every leaf as a full NumPy array on this process, also when it spans several hosts."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, jax.device_get(tree))
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def initialize_distributed(coordinator_address: str | None, num_processes: int, process_id: int) -> None:
    """Join a multi-host run (jax.distributed.initialize); nothing to do for one process.

    Call on every host before anything touches a device. coordinator_address:
    "host:port" of process 0, reachable by all; process_id in [0, num_processes).
    Afterwards jax.devices() lists every host's devices and seed_mesh() spans them.
    """
    if isinstance(num_processes, bool) or not isinstance(num_processes, (int, np.integer)) or num_processes < 1:
        raise ValueError(f"num_processes={num_processes!r}: must be an integer >= 1")
    if (isinstance(process_id, bool) or not isinstance(process_id, (int, np.integer))
            or not 0 <= process_id < num_processes):
        raise ValueError(f"process_id={process_id!r}: must be an integer in [0, num_processes={num_processes})")
    if num_processes == 1:
        return
    if not coordinator_address or not isinstance(coordinator_address, str) or ":" not in coordinator_address:
        raise ValueError(f"coordinator_address={coordinator_address!r}: must be 'host:port' of process 0")
    jax.distributed.initialize(coordinator_address=coordinator_address,
                               num_processes=int(num_processes), process_id=int(process_id))
