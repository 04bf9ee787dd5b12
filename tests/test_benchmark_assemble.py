"""experiments/benchmark.py's assembly of BENCHMARKS.md from benchmarks/*.md and the
hand-written notes in benchmarks/notes/ (a note replaces its file, an .after note follows it,
an empty note leaves the file out, a part's GPU files come after its CPU ones)."""

from pathlib import Path

import pytest

from conftest import experiment_script


def test_notes_replace_follow_and_omit(tmp_path, monkeypatch):
    bm = experiment_script("benchmark")
    b = tmp_path / "benchmarks"
    (b / "notes").mkdir(parents=True)
    for stem, text in [("gps", "GPS CPU TABLE"), ("gps_gpu", "GPS GPU TABLE"), ("rig_gpu", "RIG GPU"),
                       ("rig", "RIG CPU"), ("speed", "SPEED CPU"), ("speed_pour", "POUR GENERATED"),
                       ("speed_x", "X GENERATED")]:
        (b / f"{stem}.md").write_text(text + "\n")
    (b / "notes" / "speed_pour.md").write_text("POUR BY HAND\n")
    (b / "notes" / "speed_x.md").write_text("")
    (b / "notes" / "gps.after.md").write_text("COMMENT ON THE GPS TABLE\n")
    monkeypatch.setattr(bm, "ROOT", tmp_path)
    monkeypatch.setattr(bm, "NOTES", b / "notes")
    text = bm.assemble()
    assert (tmp_path / "BENCHMARKS.md").read_text() == text
    assert "POUR BY HAND" in text and "POUR GENERATED" not in text
    assert "X GENERATED" not in text
    order = ["## Old code against new", "SPEED CPU", "POUR BY HAND", "## Rig", "RIG CPU", "RIG GPU",
             "## GPS iteration", "GPS CPU TABLE", "COMMENT ON THE GPS TABLE", "GPS GPU TABLE"]
    pos = [text.index(s) for s in order]
    assert pos == sorted(pos), list(zip(order, pos))
    assert bm.replaced_by_notes(["speed", "gps"]) == [
        "benchmarks/speed_pour.md (benchmarks/notes/speed_pour.md)",
        "benchmarks/speed_x.md (benchmarks/notes/speed_x.md)"]


def test_seed_rows_from_a_device_log():
    """seed_figure_from_log reads bench_speed's `gps K new {...}` lines, the last of a seed
    count winning, and nothing else of the log."""
    sf = experiment_script("seed_figure_from_log")
    log = ["== 03:45 bench_speed ...", "rig 10 new {'compile_s': 8.6, 'run_s': 0.17, 'rate': 1.5e5}",
           "gps 1 new {'compile_s': 29.1, 'run_s': 0.3176, 'rate': 3.15, 'unit': 'seed-iterations/s'}",
           "gps 16 new {'compile_s': 28.6, 'run_s': 0.645, 'rate': 24.8}",
           "gps 1 new {'compile_s': 28.0, 'run_s': 0.3088, 'rate': 3.24}", "gps 4096 new failed"]
    assert sf.seed_rows(log) == [{"seeds": 1, "new_rate": 3.24, "old_rate": None},
                                 {"seeds": 16, "new_rate": 24.8, "old_rate": None}]


def _traced_probe(x):
    import jax.numpy as jnp

    return jnp.sin(x) * 3.0  # the line test_profile_maps_kernels_to_source_lines looks for


def test_profile_maps_kernels_to_source_lines(monkeypatch):
    """bench_profile.source_lines finds, in a compiled program's HLO text, the file, line and
    function that made each instruction."""
    import inspect

    import jax

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "experiments"))
    bp = experiment_script("bench_profile")
    text = jax.jit(_traced_probe).lower(jax.numpy.ones(5)).compile().as_text()
    where = bp.source_lines(text)
    line = inspect.getsourcelines(_traced_probe)[1] + 3
    assert f"test_benchmark_assemble.py:{line} (_traced_probe)" in {w.rsplit("/", 1)[-1] for w in where.values()}
    assert bp.summarize([], where, 5) == []
    events = [{"name": "fusion.1", "dur": 3.0}, {"name": "x", "dur": 2.0, "args": {"hlo_op": "%fusion.1"}},
              {"name": "gemm.2", "dur": 5.0}]
    rows = bp.summarize(events, {"fusion.1": "a.py:1 (f)", "gemm.2": "a.py:1 (f)"}, 5, kernels=True)
    got = {r["where"]: (r["kernels"], r["device_ms"]) for r in rows}
    assert got["a.py:1 (f)"] == (3, 0.01) and got["a.py (whole file)"] == (3, 0.01)
    assert got["fusion.1: a.py:1 (f)"] == (2, 0.005) and got["gemm.2: a.py:1 (f)"] == (1, 0.005)
    assert len(bp.summarize(events, {}, 5)) == 4  # without kernels: by line and by file only


def test_chunk_error_names_the_counts_a_chunk_does_not_divide(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "experiments"))
    bc = experiment_script("bench_common")
    assert bc.chunk_error("1,16,1024,4096", 512) is None  # 1 and 16 run at once
    assert bc.chunk_error("1,1000,4096", None) is None
    assert bc.chunk_error("1,1000,1536,4096", 512) == "--chunk 512: must divide the seed counts above it, not [1000]"


def test_bench_rig_reads_unroll_pairs_and_names_a_bad_one(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "experiments"))
    br = experiment_script("bench_rig")
    assert br.parse_unrolls("1x1, 5x1,2x10,default") == ((1, 1), (5, 1), (2, 10), None)
    for bad in ["5", "0x1", "5x1x2", "ax1", "1x1,"]:
        with pytest.raises(ValueError, match="--unroll entry"):
            br.parse_unrolls(bad)


def test_bench_speeds_results_note_names_the_largest_difference():
    """bench_speed's comparison of the pours' final errors: the largest |difference| from the
    new code's cold run, for the new warm runs and the old ones apart; a run of another shape
    (a different number of fills) is infinitely far."""
    import numpy as np
    from conftest import experiment_script

    note = experiment_script("bench_speed").results_note
    cold = (1.0, 0.1, np.array([1.0, -2.0, 3.0]))
    same, moved = (2.0, 0.1, cold[2].copy()), (3.0, 0.1, cold[2] + [0.0, 0.25, -0.5])
    assert note(cold, [same], None, []) == ("The pours' final errors (3 numbers): new warm against new "
                                            "cold, max |diff| 0 g. ")
    assert note(cold, [same], moved, [same]).endswith("old against new, max |diff| 0.5 g. ")
    assert "max |diff| inf g" in note(cold, [(2.0, 0.1, np.zeros(2))], None, [])


def test_suite_profile_rows_and_their_sums_by_file(tmp_path):
    """experiments/suite_profile.py records a test's wall time and its process's JAX compiles
    (one jitted function compiled in the second test only); bench_suite sums the rows by file
    and averages runs, a file missing from a run counting 0 there."""
    import json
    import os
    import subprocess
    import sys
    import time

    (tmp_path / "test_toy.py").write_text(
        "import time, jax, jax.numpy as jnp\n"
        "def test_sleeps():\n    time.sleep(0.3)\n"
        "def test_compiles():\n    jax.jit(lambda x: jnp.sin(x) * 3)(jnp.arange(7.0)).block_until_ready()\n")
    here = Path(__file__).resolve().parent.parent / "experiments"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}  # (not this worker's)
    env.update(GPSJAX_SUITE_PROFILE=str(tmp_path), JAX_PLATFORMS="cpu", GPSJAX_SUITE_SLOW_S="0",
               PYTHONPATH=os.pathsep.join([str(here), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "suite_profile", "-p", "no:cacheprovider",
                        str(tmp_path / "test_toy.py")], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    rows = [json.loads(line) for line in (tmp_path / "main.jsonl").read_text().splitlines()]
    assert [r["test"] for r in rows] == ["test_toy.py::test_sleeps", "test_toy.py::test_compiles"]
    assert rows[0]["wall_s"] >= 0.3 and "compile_s" not in rows[0]
    # the schedule: this process's name (no xdist here) and each test's end, in order
    assert {r["worker"] for r in rows} == {"main"}
    assert rows[1]["end_s"] - rows[0]["end_s"] >= 0 and rows[0]["end_s"] <= time.time()
    assert rows[1]["compiles"] >= 1 and rows[1]["compile_s"] > 0 and rows[1]["lower_s"] > 0
    # every compile named (the threshold 0 here): the jitted lambda's among them
    assert len(rows[1]["slow_compiles"]) == rows[1]["compiles"]
    assert any("lambda" in name and secs > 0 for name, secs in rows[1]["slow_compiles"]), rows[1]
    bs = experiment_script("bench_suite")
    one = [{"test": "a.py::x", "wall_s": 2.0, "compile_s": 1.0}, {"test": "a.py::y", "wall_s": 3.0},
           {"test": "b.py::z", "wall_s": 1.0, "trace_s": 0.5}]
    assert bs.by_file(one)["a.py"] == {"wall_s": 5.0, "trace_s": 0.0, "lower_s": 0.0, "compile_s": 1.0,
                                       "cache_load_s": 0.0, "compiles": 0.0}
    mean = bs.mean_by_file([{"tests": one}, {"tests": [{"test": "a.py::x", "wall_s": 1.0}]}])
    assert mean["a.py"]["wall_s"] == 3.0 and mean["b.py"]["wall_s"] == 0.5 and mean["b.py"]["trace_s"] == 0.25
