"""The files of a run: results.json and errors.csv (atomic writes), the orbax checkpoints
(save, restore, resume checks, damaged ones moved aside) and the folder's lock."""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Optional

from gpsjax.experiment.configs import upgrade_config
from gpsjax.experiment.results import errors_array, finite_or_none

CONFIG_FILE = "experiment_config.json"
LOCK_FILE = "run.lock"  # in out: held (flock) by the run writing there, with its PID and host
DAMAGED_DIR = "checkpoints_damaged"  # in out: checkpoints that failed to restore, moved aside


def check_out(out) -> Path:
    """out as a Path; ValueError when it is a file, or cannot be made or written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out={str(out)!r}: is a file, not a folder")
    p = out.absolute()
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise ValueError(f"out={str(out)!r}: cannot be made: {str(p)!r} is a file")
    if not os.access(p, os.W_OK | os.X_OK):
        raise ValueError(f"out={str(out)!r}: {str(p)!r} is not writable")
    for sub in ("checkpoints", "results.json", "errors.csv", LOCK_FILE):
        q = out / sub
        if q.exists() and (q.is_dir() != (sub == "checkpoints")):
            raise ValueError(f"out={str(out)!r}: {str(q)!r} is a {'folder' if q.is_dir() else 'file'}")
    return out


def _resume_view(config: dict) -> dict:
    config = upgrade_config(config)
    exp = config["experiment"]
    return {"rig": config["rig"], "task": config["task"], "gps": config["gps"],
            "seeds": exp["seeds"], "seed": exp["seed"]}


def _atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary file beside path, then os.replace: never a half-written file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj) -> None:
    """obj as strict JSON (non-finite numbers as null) written atomically."""
    _atomic_write(Path(path), (json.dumps(finite_or_none(obj), indent=1, allow_nan=False) + "\n").encode())


def errors_csv(results: dict) -> str:
    """iteration, seed, e_0 .. e_{N-1} (the single rollouts), then the eval draws' mean,
    90th percentile and max |error|, fraction within the tolerance and converged (0/1):
    one line per iteration and seed."""
    seed0 = results["config"]["experiment"]["seed"]
    e = errors_array(results)
    N = len(results["fills_g"])
    stats = ("mean_abs_error_g", "p90_abs_error_g", "max_abs_error_g", "within_tolerance", "converged")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["iteration", "seed"] + [f"e_{c}" for c in range(N)] + [f"eval_{k}" for k in stats])
    for r, ei in zip(results["iterations"], e):
        for k, ek in enumerate(ei):
            ev = [r["eval"][q][k] if r.get("eval") else None for q in stats]
            ev = [repr(float(x)) if x is not None else "nan" for x in ev]
            w.writerow([r["iteration"], seed0 + k] + [repr(float(x)) for x in ek] + ev)
    return buf.getvalue()


def write_outputs(out: Path, results: dict) -> None:
    write_json(out / "results.json", results)
    _atomic_write(out / "errors.csv", errors_csv(results).encode())


def _manager(ckpt_dir: Path, max_to_keep: int):
    import orbax.checkpoint as ocp

    # the items' handlers named up front, so that reading a checkpoint's metadata (_restore)
    # knows how to read them
    return ocp.CheckpointManager(
        ckpt_dir.absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        item_handlers={"state": ocp.StandardCheckpointHandler(), "history": ocp.JsonCheckpointHandler()})


def _save(mngr, step: int, state, history: dict) -> None:
    import orbax.checkpoint as ocp

    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                            history=ocp.args.JsonSave(history)))


def _restore(mngr, step: int, state_shape):
    import orbax.checkpoint as ocp

    from gpsjax.gps.state import upgrade_fields

    # a checkpoint of an older GPSState lacks fields added since: restore those it has
    # (their shapes as now) and fill in the rest as the older code behaved
    saved = mngr.item_metadata(step)["state"]
    saved = getattr(saved, "tree", saved)
    names = list(state_shape.__dataclass_fields__)
    older = isinstance(saved, dict) and not set(names) <= set(saved)
    target = {f: getattr(state_shape, f) for f in names if f in saved} if older else state_shape
    r = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                   history=ocp.args.JsonRestore()))
    return (upgrade_fields(r["state"]) if older else r["state"]), r["history"]


def checkpoint_steps(ckpt: Path) -> list[int]:
    """The iterations with a (finished) checkpoint in ckpt, ascending."""
    return sorted(int(p.name) for p in ckpt.iterdir() if p.is_dir() and p.name.isdigit()) \
        if ckpt.is_dir() else []


def _check_resumable(out: Path, config: dict, iterations: int, resume: bool) -> list[int]:
    """The checkpointed iterations to try resuming from, newest first ([]: start afresh);
    raises ValueError when the checkpoints belong to another config, or exist without
    resume. A config file without checkpoints (a run that stopped before its first)
    does not count."""
    ckpt = out / "checkpoints"
    cfg_file = ckpt / CONFIG_FILE
    steps = checkpoint_steps(ckpt)
    if not steps:
        return []
    if not resume:
        raise ValueError(f"out={str(out)!r} already holds checkpoints of a run: pass --resume to "
                         f"continue it, --overwrite to start afresh, or another --out")
    if cfg_file.exists():
        try:
            have = _resume_view(json.loads(cfg_file.read_text()))
        except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
            raise ValueError(f"resume: {str(cfg_file)!r}, the config the checkpoints belong to, is "
                             f"damaged ({type(e).__name__}: {e}); restore it from results.json's "
                             f"\"config\", or pass --overwrite to start afresh") from None
        want = _resume_view(config)
        if want != have:
            diffs = _diff(have, want)
            raise ValueError(f"resume: the checkpoints in {str(ckpt)!r} were made with another "
                             f"config; differences (checkpoint -> now): {'; '.join(diffs[:8])}")
    if steps[-1] > iterations:
        raise ValueError(f"iterations={iterations}: the latest checkpoint is already at iteration "
                         f"{steps[-1]}")
    return steps[::-1]


def _restore_intact(ckpt: Path, steps: list[int], state_shape, log) -> tuple:
    """Restore the newest checkpoint of steps (newest first) that restores whole ->
    (step, state, history, damaged: [(step, path, why)]). Each one that fails is
    reported through log by its path; ValueError when none restores."""
    damaged = []
    mngr = _manager(ckpt, 1000)
    try:
        for step in steps:
            path = ckpt / str(step)
            try:
                state, hist = _restore(mngr, step, state_shape)
                rows, timing = hist["rows"], hist["timing"]
                if len(rows) != step or [r["iteration"] for r in rows] != list(range(1, step + 1)) \
                        or not {"compile_s", "run_s"} <= set(timing):
                    raise ValueError(f"its history holds {len(rows)} rows, not iterations 1..{step}")
            except Exception as e:  # orbax and tensorstore raise many kinds
                why = f"{type(e).__name__}: {str(e).strip().splitlines()[0][:300] if str(e).strip() else ''}"
                damaged.append((step, path, why))
                log(f"resume: the checkpoint {str(path)!r} fails to restore ({why})")
                continue
            if damaged:
                log(f"resume: falling back to the newest intact checkpoint, iteration {step} "
                    f"({str(path)!r}); the damaged one(s) go to {str(ckpt.parent / DAMAGED_DIR)!r}")
            return step, state, hist, damaged
    finally:
        mngr.close()
    raise ValueError(f"resume: no checkpoint in {str(ckpt)!r} restores: "
                     + "; ".join(f"{p}: {w}" for _, p, w in damaged)
                     + "; pass --overwrite to start afresh")


def _move_damaged(out: Path, damaged) -> None:
    """Move the damaged checkpoints out of the manager's way, to out/checkpoints_damaged/."""
    if not damaged:
        return
    dest = out / DAMAGED_DIR
    dest.mkdir(exist_ok=True)
    for step, path, _ in damaged:
        target = dest / str(step)
        k = 1
        while target.exists():
            target, k = dest / f"{step}.{k}", k + 1
        if path.exists():
            os.replace(path, target)


class RunLock:
    """The lock on out for the whole run: out/run.lock, flock'ed (the kernel drops the
    lock when the process dies, however it dies) and holding the holder's PID and host.

    acquire() raises ValueError when another live run holds it, or when a lock left by a
    process on another host cannot be checked (with the command to clear it); it takes
    over a stale lock of a dead process on this host and returns a note saying so.
    """

    def __init__(self, out: Path):
        self.path = Path(out) / LOCK_FILE
        self.fd = None

    @staticmethod
    def _read(path_or_fd) -> dict:
        try:
            if isinstance(path_or_fd, int):
                os.lseek(path_or_fd, 0, 0)
                text = os.read(path_or_fd, 65536).decode()
            else:
                text = Path(path_or_fd).read_text()
            info = json.loads(text)
            return info if isinstance(info, dict) else {}
        except (OSError, ValueError):
            return {}

    def acquire(self) -> Optional[str]:
        host, pid = socket.gethostname(), os.getpid()
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                info = self._read(fd)
                os.close(fd)
                who = (f"process {info.get('pid')} on {info.get('host')} (started {info.get('started')})"
                       if info else "another process")
                raise ValueError(f"out={str(self.path.parent)!r} is in use: {str(self.path)!r} is held "
                                 f"by {who}. Wait for that run to end, or pass another --out") from None
            try:  # the file may have been removed by its last holder before our flock
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = self._read(fd)
        note = None
        if old:
            if old.get("host") != host:
                fcntl.flock(fd, fcntl.LOCK_UN)
                os.close(fd)
                raise ValueError(
                    f"out={str(self.path.parent)!r}: {str(self.path)!r} was left by process "
                    f"{old.get('pid')} on host {old.get('host')!r} (started {old.get('started')}), "
                    f"which this host ({host}) cannot check. If no run uses that folder any more, "
                    f"clear the lock with: rm {str(self.path)!r}")
            note = (f"note: {str(self.path)!r} was left by process {old.get('pid')} on {host} "
                    f"(started {old.get('started')}), which no longer holds it (killed?): a stale "
                    f"lock, taken over")
        info = {"pid": pid, "host": host, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        os.fsync(fd)
        self.fd = fd
        return note

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if os.stat(self.path).st_ino == os.fstat(self.fd).st_ino:
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


def _stale_temporaries(out: Path) -> list[Path]:
    """The temporary files of _atomic_write left by a killed run."""
    return [p for d in (out, out / "checkpoints") if d.is_dir() for p in d.iterdir()
            if p.is_file() and p.name.startswith(".") and p.name.endswith(".tmp")]


def _diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: {a!r} -> {b!r}"]


def _missing_dirs(out: Path) -> list[Path]:
    """out and those of its parents that do not exist yet, outermost first."""
    missing, p = [], out.absolute()
    while not p.exists():
        missing.append(p)
        p = p.parent
    return missing[::-1]


def _remove_empty(made: list[Path]) -> None:
    for d in made[::-1]:
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
