"""Traced programs kept on disk with `jax.export`, so that a rerun skips tracing and lowering.

JAX's persistent compilation cache saves the compile, but its key is the lowered program, so
every run still traces and lowers init, iteration and evaluation first: about 8 s of a warm
`make pour` on two cores, a fifth of the run. Here each program is traced once, exported
(StableHLO with its input and output shapes) and written to a folder beside the compilation
cache; a later run with the same key deserializes it in milliseconds and compiles
``jax.jit(exported.call)``, which the compilation cache then serves. Cold runs take the same
path (trace, export, compile the exported program), so the cached compile is the one a warm
run asks for, and its results are those of the traced program bit for bit (tested).

The key (:func:`program_key`) holds everything a trace depends on: the configs, the seed
count, the platform and device kind, the versions of the traced libraries, JAX's flags that
change a trace (x64, the PRNG, promotion, matmul precision) and a digest of every file in the
gpsjax package. A program whose code or configuration changed
therefore gets a new entry; an entry that cannot be read is traced again and rewritten.
Entries are pickles (the pytree structures of the arguments and results, with the exported
bytes); load them only from a folder you trust, as you would the code.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional

import jax
import numpy as np
from jax import export

from gpsjax.experiment.results import dist_version

FORMAT = 1  # of the entries' files; bump when what they hold changes
_TRACED = ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx", "numpy")
_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
          "jax_numpy_rank_promotion", "jax_threefry_partitionable", "jax_default_prng_impl")


class Entry(NamedTuple):
    """One exported program and the pytree structures around its flat arguments and results."""

    exported: export.Exported
    in_tree: Any  # of the argument tuple
    out_tree: Any


class Flat:
    """The compiled entry, called like the traced function: fn(*args) -> its pytree result."""

    def __init__(self, entry: Entry):
        self.entry = entry
        sds = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in entry.exported.in_avals]
        self.compiled = jax.jit(entry.exported.call).lower(*sds).compile()

    def __call__(self, *args):
        return jax.tree.unflatten(self.entry.out_tree, self.compiled(*_leaves(self.entry, args)))


def _leaves(entry: Entry, args) -> list:
    """args' leaves, checked against the structure the entry takes (TypeError naming both)."""
    leaves, tree = jax.tree.flatten(args)
    if tree != entry.in_tree:
        raise TypeError(f"arguments of structure {tree}; this program takes {entry.in_tree}")
    return leaves


def function(entry: Entry) -> Callable:
    """The entry as a function of its pytree arguments to call inside a traced program
    (`exported.call`): e.g. one device's program inside a shard_map over devices."""

    def call(*args):
        return jax.tree.unflatten(entry.out_tree, entry.exported.call(*_leaves(entry, args)))

    return call


def out_shape(entry: Entry):
    """The entry's result as a pytree of ShapeDtypeStructs."""
    return jax.tree.unflatten(entry.out_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype)
                                               for a in entry.exported.out_avals])


def export_flat(fn: Callable, *args) -> Entry:
    """Trace fn(*args) (args: arrays or ShapeDtypeStructs, any pytrees) and export it as a
    function of the flat leaves."""
    leaves, in_tree = jax.tree.flatten(args)
    box = {}

    def flat(*xs):
        out, box["tree"] = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
        return out

    exported = export.export(jax.jit(flat))(*leaves)
    return Entry(exported, in_tree, box["tree"])


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    """sha256 of every file of the gpsjax package (paths and bytes)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def _canonical(x):
    """x as nested tuples whose repr is exact: dataclasses field by field, arrays by their
    bytes (numpy's repr elides the middle of large arrays), the rest by repr."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return (type(x).__qualname__,) + tuple((f.name, _canonical(getattr(x, f.name)))
                                               for f in dataclasses.fields(x))
    if isinstance(x, (tuple, list)):
        return tuple(_canonical(v) for v in x)
    if isinstance(x, dict):
        return tuple(sorted((repr(k), _canonical(v)) for k, v in x.items()))
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        a = np.asarray(x)
        return ("array", str(a.dtype), a.shape, hashlib.sha256(a.tobytes()).hexdigest())
    return repr(x)


def program_key(*parts) -> str:
    """A hex key for a program: parts (configs, seed counts, a name) plus what every trace
    depends on: the platform, the traced libraries' versions, JAX's flags that change what a
    trace produces, and the gpsjax package's files."""
    d = jax.devices()[0]
    flags = tuple((f, str(getattr(jax.config, f))) for f in _FLAGS)
    what = (FORMAT, _canonical(parts), d.platform, d.device_kind, tuple(dist_version(n) for n in _TRACED),
            flags, _source_digest())
    return hashlib.sha256(repr(what).encode()).hexdigest()[:32]


def default_store() -> Optional[Path]:
    """The folder of exported programs: `gpsjax_programs/` inside JAX's persistent compilation
    cache folder while that cache is on (the CLI's --cache-dir), else None (nothing kept)."""
    cache = jax.config.jax_compilation_cache_dir
    return None if not cache else Path(cache) / "gpsjax_programs"


def load(store: Optional[Path], key: str) -> Optional[Entry]:
    """The entry under key, or None if there is none or it cannot be read."""
    if store is None:
        return None
    try:
        d = pickle.loads((Path(store) / f"{key}.pkl").read_bytes())
        if d.get("format") != FORMAT:
            return None
        return Entry(export.deserialize(bytearray(d["exported"])), d["in_tree"], d["out_tree"])
    except Exception:  # none yet, or a damaged or foreign file: traced again and overwritten
        return None


def save(store: Optional[Path], key: str, entry: Entry) -> None:
    """Write the entry under key atomically (a temporary file renamed into place), so a
    killed run leaves the old entry or none, never half of one. An unwritable store is
    skipped: the run goes on without it."""
    if store is None:
        return
    blob = pickle.dumps({"format": FORMAT, "exported": entry.exported.serialize(),
                         "in_tree": entry.in_tree, "out_tree": entry.out_tree})
    tmp = None
    try:
        Path(store).mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=store, prefix=f".{key}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, Path(store) / f"{key}.pkl")
    except OSError:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)


def stored(store: Optional[Path], key: str, trace: Callable[[], Entry]) -> Entry:
    """The entry under key from the store, or trace() (-> Entry), saved there."""
    entry = load(store, key)
    if entry is None:
        entry = trace()
        save(store, key, entry)
    return entry


def traced(store: Optional[Path], parts: tuple, fn: Callable, *args) -> Entry:
    """fn(*args)'s entry under program_key(*parts): from the store, or traced and exported
    (export_flat) and saved there."""
    return stored(store, program_key(*parts), lambda: export_flat(fn, *args))
