"""The package's import boundaries, read from its source (ast), so a new import that
crosses one fails here.

- the learner (dynamics/, control/, policy/, gps/, history.py, health.py) imports nothing
  of the rig, the tasks or the layers on top, and no MuJoCo: it is written against
  ``gpsjax.gps.Problem``;
- the rig imports nothing of the learner or the tasks;
- nothing in gpsjax/ imports experiments/, and nothing but the CLI module imports the
  CLI packages (typer, tqdm) when it is imported;
- (read from the same source) no module over 400 lines, no function over 60.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "gpsjax"
LEARNER = ("gpsjax.dynamics", "gpsjax.control", "gpsjax.policy", "gpsjax.gps", "gpsjax.history",
           "gpsjax.health")
RIG = ("gpsjax.rig",)
CLI_PACKAGES = ("typer", "tqdm", "click", "rich")
CLI_MODULES = ("gpsjax.experiment.cli",)  # the command line itself


def module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, top_level_only: bool = False, here: str | None = None) -> list[tuple[str, int]]:
    """(module imported, line) of every import in path, the module `here` (default: its
    name in gpsjax/), relative ones resolved; with top_level_only, those that run when the
    module is imported (not in functions)."""
    tree = ast.parse(path.read_text(), str(path))
    here = here or module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    nodes = list(ast.walk(tree))
    if top_level_only:
        nodes, todo = [], list(tree.body)
        while todo:
            node = todo.pop(0)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            nodes.append(node)
            todo.extend(ast.iter_child_nodes(node))
    out = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            out += [(base, node.lineno)] + [(f"{base}.{a.name}", node.lineno) for a in node.names]
    return out


def within(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


MODULES = {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def violations(allowed, banned=(), modules=None) -> list[str]:
    """Imports by the modules within `allowed` of gpsjax modules outside it (but the shared
    ones) and of the banned third-party packages."""
    bad = []
    for name, path in (modules or MODULES).items():
        if not within(name, allowed):
            continue
        for imp, line in imports(path, here=name):
            crossing = imp.startswith("gpsjax") and not (within(imp, allowed) or imp == "gpsjax"
                                                         or within(imp, ("gpsjax.config",)))
            if crossing or within(imp, banned):
                bad.append(f"{name}:{line} imports {imp}")
    return bad


def test_the_learner_imports_only_itself():
    assert violations(LEARNER, banned=("mujoco",)) == []


def test_the_rig_imports_neither_the_learner_nor_a_task():
    assert violations(RIG) == []


def test_the_library_imports_no_experiments_and_no_cli_package():
    bad = []
    for name, path in MODULES.items():
        for imp, line in imports(path):
            if within(imp, ("experiments",)):
                bad.append(f"{name}:{line} imports {imp}")
        if name in CLI_MODULES:
            continue
        for imp, line in imports(path, top_level_only=True):
            if within(imp, CLI_PACKAGES):
                bad.append(f"{name}:{line} imports {imp} when imported")
    assert bad == []


def test_the_checks_catch_a_crossing(tmp_path):
    """The reader finds what a crossing import looks like (absolute, relative, in a function)."""
    p = tmp_path / "probe.py"
    p.write_text("import gpsjax.rig.rig\nfrom ..tasks import pouring\ndef f():\n    import typer\n")
    found = [imp for imp, _ in imports(p, here="gpsjax.gps.probe")]
    assert found == ["gpsjax.rig.rig", "gpsjax.tasks", "gpsjax.tasks.pouring", "typer"]
    assert [imp for imp, _ in imports(p, True, "gpsjax.gps.probe")] == found[:3]
    assert len(violations(LEARNER, modules={"gpsjax.gps.probe": p})) == 3


MAX_FILE_LINES, MAX_FUNCTION_LINES = 400, 60


def test_no_file_or_function_in_the_package_is_too_long():
    """Every module of gpsjax/ within MAX_FILE_LINES and every function (its whole def,
    docstring included) within MAX_FUNCTION_LINES: long ones are split into named parts."""
    bad = []
    for name, path in MODULES.items():
        text = path.read_text()
        if len(text.splitlines()) > MAX_FILE_LINES:
            bad.append(f"{name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text, str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    bad.append(f"{name}:{node.lineno} {node.name}: {n} lines")
    assert bad == []


def test_importing_the_library_loads_no_cli_package():
    """Every library module imported in a fresh interpreter (one, for both packages: each
    start imports JAX and MuJoCo) loads neither of the CLI's first two packages, and prints
    nothing: not MJX's notice that the optional Warp backend is absent (gpsjax.rig drops it)."""
    names = [n for n in MODULES if n not in CLI_MODULES]
    packages = CLI_PACKAGES[:2]
    code = ("import sys\n" + "".join(f"import {n}\n" for n in names)
            + f"print({{p: p in sys.modules for p in {packages!r}}})")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=PKG.parent, check=True)
    assert out.stdout.splitlines() == [repr({p: False for p in packages})]


def test_the_warp_notice_alone_is_dropped():
    """gpsjax.rig drops exactly MJX's two Warp lines from its import's output, and keeps
    every other line, in order, with its line ends."""
    from gpsjax.rig import without_warp_notice

    text = ("a\nFailed to import warp: No module named 'warp'\nb: Failed to import warp\n"
            "Failed to import mujoco_warp: No module named 'warp'\nc")
    assert without_warp_notice(text) == "a\nb: Failed to import warp\nc"
    assert without_warp_notice("") == ""


def test_the_gpu_flags_are_added_unless_the_user_chose():
    """gpsjax adds its command-buffer flags to XLA_FLAGS, keeps the user's other flags, and
    leaves XLA_FLAGS alone where it already names the command buffers or
    GPSJAX_XLA_DEFAULTS=1."""
    from gpsjax import GPU_XLA_FLAGS, _add_gpu_flags

    env = {}
    _add_gpu_flags(env)
    assert env["XLA_FLAGS"] == GPU_XLA_FLAGS
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/d"}
    _add_gpu_flags(env)
    assert env["XLA_FLAGS"] == "--xla_dump_to=/tmp/d " + GPU_XLA_FLAGS
    for env in ({"XLA_FLAGS": "--xla_gpu_enable_command_buffer="}, {"GPSJAX_XLA_DEFAULTS": "1"}):
        before = dict(env)
        _add_gpu_flags(env)
        assert env == before


def test_importing_gpsjax_sets_the_flags_before_the_backend_starts_and_tune_gc():
    """In a fresh interpreter (one, for both checks: each start imports JAX) the flags are in
    XLA_FLAGS once gpsjax is imported, and the backend (the CPU here, which ignores GPU flags)
    still starts and computes. And Python's collector: importing gpsjax leaves it as it was;
    tune_gc() freezes what is alive and raises the young threshold; a second call changes
    nothing; a threshold below 1 is refused by name."""
    code = ("import gc, os, gpsjax, jax.numpy as jnp\n"
            "assert gpsjax.GPU_XLA_FLAGS in os.environ['XLA_FLAGS']; x = float(jnp.ones(3).sum())\n"
            "t0 = gc.get_threshold(); gpsjax.tune_gc(); t1 = gc.get_threshold()\n"
            "frozen = gc.get_freeze_count(); gpsjax.tune_gc(999); t2 = gc.get_threshold()\n"
            "try:\n gpsjax.tune_gc(0); bad = None\nexcept ValueError as e:\n bad = str(e)\n"
            "print(repr((x, t0, t1, t2, frozen > 0, bad)))")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "GPSJAX_XLA_DEFAULTS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=PKG.parent)
    assert out.returncode == 0, out.stderr
    import ast
    x, t0, t1, t2, frozen, bad = ast.literal_eval(out.stdout.strip().splitlines()[-1])
    assert x == 3.0
    assert t0 == (700, 10, 10) and t1 == t2 == (50_000, 20, 20) and frozen
    assert bad is not None and "threshold0=0" in bad


def test_the_cli_tunes_the_collector_first(monkeypatch):
    """The CLI calls gpsjax.tune_gc before anything else, a bad value's run included."""
    import gpsjax
    from typer.testing import CliRunner
    from gpsjax import experiment as ex

    calls = []
    monkeypatch.setattr(gpsjax, "tune_gc", lambda *a: calls.append(a))
    r = CliRunner().invoke(ex.app, ["--iterations", "0"])
    assert r.exit_code != 0 and "iterations" in r.output and calls == [()]


# the experiment scripts that trace or run programs outside pour.py
SCRIPTS = ("evaluate", "evaluate_seeds", "diagnose", "baselines", "first_iteration", "make_results",
           "run_many_seeds")


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_scripts_start_as_the_cli_does(name):
    """Each script's main begins (after its docstring) with gpsjax.experiment.cli.script_start():
    the collector tuned and the compilation cache on, as pour.py's runs have them."""
    path = PKG.parent / "experiments" / f"{name}.py"
    main = next(n for n in ast.parse(path.read_text()).body if isinstance(n, ast.FunctionDef) and n.name == "main")
    body = main.body[1:] if isinstance(main.body[0], ast.Expr) and isinstance(main.body[0].value, ast.Constant) else main.body
    call = body[0].value if isinstance(body[0], ast.Expr) else None
    assert isinstance(call, ast.Call) and getattr(call.func, "id", None) == "script_start", \
        f"experiments/{name}.py: main's first statement is not script_start()"
