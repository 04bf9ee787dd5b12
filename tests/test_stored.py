"""Programs kept on disk (gpsjax.experiment.stored): the loaded program computes what the
traced one does, bit for bit; a damaged entry is traced again; the key follows the configs
and the code; a rerun of build_programs traces nothing and gives the same states."""

from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from gpsjax import experiment as ex
from gpsjax.experiment import programs, stored
import notebook_utils as nbu

RIG, TASK, GPS = nbu.gps_configs(small=True)  # test_experiment's tiny configuration


@struct.dataclass
class Node:
    A: jax.Array  # [3, 3]
    b: jax.Array  # [3]
    name: str = struct.field(pytree_node=False, default="node")


class Pair(NamedTuple):
    node: Node
    w: dict


def _fn(p: Pair, x):
    """A pytree in, a pytree out, with a loop and a solve (not only elementwise ops)."""
    y = jax.lax.fori_loop(0, 3, lambda i, y: jnp.tanh(p.node.A @ y + p.node.b), x)
    return {"y": y, "s": jnp.linalg.solve(p.node.A @ p.node.A.T + jnp.eye(3), y) * p.w["scale"]}, Node(
        p.node.A.T, y, name=p.node.name + "'")


def _inputs(seed):
    r = np.random.default_rng(seed)
    return Pair(Node(jnp.asarray(r.normal(size=(3, 3))), jnp.asarray(r.normal(size=3))),
                {"scale": jnp.asarray(r.normal())}), jnp.asarray(r.normal(size=3))


def _same(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    # NaN where both hold it is the same (held_eval_errors is NaN until an iteration keeps a policy)
    eq = lambda x, y: np.array_equal(x, y, equal_nan=x.dtype.kind in "fc")
    return ta == tb and all(eq(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_a_loaded_program_equals_the_traced_function(tmp_path):
    args = _inputs(0)
    sds = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), args)
    stored.save(tmp_path, "k", stored.export_flat(_fn, *sds))
    prog = stored.Flat(stored.load(tmp_path, "k"))
    for seed in range(3):  # fresh inputs of the same shapes
        args = _inputs(seed)
        assert _same(prog(*args), jax.jit(_fn)(*args))
    out, node = prog(*args)
    assert node.name == "node'"  # the static field comes back with the structure
    assert jax.tree.map(lambda a: a.shape, stored.out_shape(prog.entry)) == jax.tree.map(
        lambda a: a.shape, (out, node))
    with pytest.raises(TypeError, match="structure"):
        prog(args[0], {"x": args[1]})


def test_stored_traces_once_and_again_for_a_damaged_entry(tmp_path):
    sds = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), _inputs(0))
    traces = []

    def trace():
        traces.append(1)
        return stored.export_flat(_fn, *sds)

    first = stored.stored(tmp_path, "k", trace)
    again = stored.stored(tmp_path, "k", trace)
    assert len(traces) == 1 and again.in_tree == first.in_tree
    assert again.exported.mlir_module_serialized == first.exported.mlir_module_serialized
    path = tmp_path / "k.pkl"
    path.write_bytes(path.read_bytes()[:100])  # as a disk that filled up would leave it
    assert stored.load(tmp_path, "k") is None
    stored.stored(tmp_path, "k", trace)
    assert len(traces) == 2 and stored.load(tmp_path, "k") is not None  # rewritten whole
    assert sorted(os.listdir(tmp_path)) == ["k.pkl"]  # no temporary files left
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    stored.stored(blocked, "k", trace)  # an unwritable store: the program, not kept
    assert len(traces) == 3 and blocked.read_text() == "not a folder"
    assert stored.load(None, "k") is None and stored.default_store() is not None  # (conftest's cache)


def test_the_key_follows_the_configs_and_the_code(monkeypatch):
    k = stored.program_key(RIG, TASK, GPS, 1, "iteration")
    assert k == stored.program_key(RIG, dataclasses.replace(TASK), GPS, 1, "iteration")
    assert k != stored.program_key(RIG, TASK, GPS, 2, "iteration")
    assert k != stored.program_key(RIG, TASK, dataclasses.replace(GPS, eta=GPS.eta * 2), 1, "iteration")
    assert k != stored.program_key(RIG, TASK, GPS, 1, "init")
    big = np.arange(5000.0)  # numpy's repr elides its middle: the key must not
    assert stored.program_key(big) != stored.program_key(np.where(big == 2500.0, 2500.5, big))
    assert stored.program_key(big) == stored.program_key(big.copy())
    before = jax.config.jax_threefry_partitionable  # a flag that changes the traced PRNG
    try:
        jax.config.update("jax_threefry_partitionable", not before)
        assert k != stored.program_key(RIG, TASK, GPS, 1, "iteration")
    finally:
        jax.config.update("jax_threefry_partitionable", before)
    assert k == stored.program_key(RIG, TASK, GPS, 1, "iteration")
    monkeypatch.setattr(stored, "_source_digest", lambda: "another version of gpsjax")
    assert k != stored.program_key(RIG, TASK, GPS, 1, "iteration")


def test_a_rerun_of_build_programs_traces_nothing_and_computes_the_same(monkeypatch):
    """build_programs keeps its programs in the default store (conftest's cache folder): a new
    build of the same configuration, with the process's caches cleared as in a new process,
    loads them, traces nothing, and computes what the first build's programs do, bit for bit.
    (This file runs in test_experiment's process, conftest.SHARED_PROCESS: the first build is
    that file's, so the suite traces these programs once.)"""
    store = stored.default_store()
    first = ex.build_programs(RIG, TASK, GPS, 1)
    for what in ("init", "iteration"):  # written by the first build
        assert stored.load(store, stored.program_key(*programs._store_key(RIG, TASK, GPS, 1, what))) is not None
    keys = ex.seed_keys(5, 1)
    s1, m1 = first.iteration(first.init(keys))
    ev1 = first.evaluate(4)[0]  # 4 fills, as test_experiment's runs (its compiled program)

    def no_trace(*a, **kw):
        raise AssertionError("traced again")

    programs._init_entry.cache_clear()
    monkeypatch.setattr(stored, "export_flat", no_trace)
    try:
        again = programs._build_programs.__wrapped__(RIG, TASK, GPS, 1, 1, store)
        s2, m2 = again.iteration(again.init(keys))
        assert _same((s1, m1), (s2, m2))
        assert jax.tree.map(lambda a: (a.shape, a.dtype), again.state_shape) == jax.tree.map(
            lambda a: (a.shape, a.dtype), first.state_shape)
        fills = jnp.asarray([210.0, 270.0, 330.0, 390.0])
        assert _same(ev1(s1.params, fills, keys), again.evaluate(4)[0](s2.params, fills, keys))
    finally:
        programs._init_entry.cache_clear()
