"""gpsjax: guided policy search with delayed sensor measurements, in JAX.

The whole package computes in float64. Grams (up to a few hundred), radians
and their squares meet in the same covariance matrices and Riccati recursions,
and the mass balance of the rig is checked to 1e-3 g over thousands of physics
steps; float32 is not enough for either. Importing gpsjax therefore turns on
``jax_enable_x64`` before any array is made.

On a GPU the rollouts are 2,500 dependent physics steps, so their time is the
launches, not the arithmetic. Importing gpsjax therefore also adds XLA's command
buffers for while loops and conditionals (CUDA graphs; ``GPU_XLA_FLAGS``) to
``XLA_FLAGS``, unless that already names ``xla_gpu_enable_command_buffer`` or
``GPSJAX_XLA_DEFAULTS=1`` asks for XLA's own defaults. It must happen before
JAX starts its backend, so import gpsjax before making any array. The CPU
ignores these flags; on an H200 they made the rig at batch 10 1.56x faster and
changed a run's numbers at float64 rounding (BENCHMARKS.md, 2026-12-20).

``gpsjax.load_policy(run_dir, seed=0, step=None)``: a trained run's policy
(``gpsjax.trained``; imported on first use).
"""

import os

GPU_XLA_FLAGS = ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,"
                 "CONDITIONAL --xla_gpu_graph_min_graph_size=1")


def _add_gpu_flags(environ=os.environ) -> None:
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("GPSJAX_XLA_DEFAULTS", "0") != "1" and "xla_gpu_enable_command_buffer" not in flags:
        environ["XLA_FLAGS"] = f"{flags} {GPU_XLA_FLAGS}".strip()


_add_gpu_flags()

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads them when it starts)

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"


def tune_gc(threshold0: int = 50_000) -> None:
    """Let Python's cyclic garbage collector run less often, for a process that traces JAX
    programs: the CLI (gpsjax.experiment.cli) and the tests (tests/conftest.py) call it.

    Tracing allocates millions of short-lived objects (tracers, jaxpr equations). At
    Python's default threshold (a young collection every 700 net allocations) the collector
    runs thousands of times in one trace, and each full collection walks every object alive,
    the imported jax, mujoco and flax included. ``gc.freeze()`` moves the objects alive now
    (call it after the imports) out of the collector's reach, and ``threshold0`` makes the
    young collections rarer. Cycles are still collected, later. The default GPS iteration
    traced 1.30x faster and lowered 1.25x faster (BENCHMARKS.md, ``experiments/bench_trace.py
    --name trace_gc``); the compiled programs are the same. Not done on import: a process's
    collector is its program's choice. Once a process: a later call (the tests call the CLI
    in-process) changes nothing, so what later calls' callers made is still collected.
    """
    import gc

    if threshold0 < 1:
        raise ValueError(f"threshold0={threshold0}: must be >= 1")
    global _gc_tuned
    if _gc_tuned:
        return
    _gc_tuned = True
    gc.collect()  # (so that no garbage of the imports is frozen for good)
    gc.freeze()
    gc.set_threshold(threshold0, 20, 20)


_gc_tuned = False  # whether tune_gc ran in this process


def __getattr__(name):
    if name == "load_policy":  # lazily: gpsjax.trained imports the whole package
        from gpsjax.trained import load_policy

        return load_policy
    raise AttributeError(f"module 'gpsjax' has no attribute {name!r}")
