"""gpsjax.rig: the pouring rig on MuJoCo MJX (rig.py), its wrist (wrist.py), water and scale.

MJX is imported here, before any module of the package: without the optional NVIDIA Warp
backend its import prints "Failed to import warp: ..." and "Failed to import mujoco_warp:
..." to stdout, which read like an error at the start of every run. The rig runs MJX's JAX
backend only, so those two lines are dropped; anything else the import prints is kept.
"""

from __future__ import annotations

import contextlib
import io
import sys

# the lines mujoco.mjx.warp prints when Warp is absent (mujoco-mjx 3.17)
WARP_ABSENT = ("Failed to import warp:", "Failed to import mujoco_warp:")


def without_warp_notice(text: str) -> str:
    """text (an import's stdout) without its WARP_ABSENT lines."""
    return "".join(line for line in text.splitlines(True) if not line.startswith(WARP_ABSENT))


def _import_mjx() -> None:
    if "mujoco.mjx" in sys.modules:  # imported already: it prints nothing again
        return
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            import mujoco.mjx  # noqa: F401
    finally:  # a failed import's output too
        sys.stdout.write(without_warp_notice(out.getvalue()))


_import_mjx()
