"""An offscreen picture of the rig: the wrist and cup of gpsjax.rig.wrist, rendered by
MuJoCo in a fresh process per GL backend (the animation's and the notebooks' pictures)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from gpsjax.config import RigConfig


# The child imports MuJoCo alone, not gpsjax (whose import starts JAX and MJX: 2.5 s of a
# 3 s child on two cores, once per backend tried): the parent sends the model's MJCF.
_RENDER_SCRIPT = r"""
import json, sys
import numpy as np
import mujoco
args = json.loads(sys.argv[1])
model = mujoco.MjModel.from_xml_string(args["mjcf"])
data = mujoco.MjData(model)
cam = mujoco.MjvCamera()
cam.lookat[:] = args["lookat"]
cam.distance, cam.azimuth, cam.elevation = args["distance"], args["azimuth"], args["elevation"]
cup = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "cup")
r, half_h = model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "cup")][:2]
frames = []
with mujoco.Renderer(model, args["height"], args["width"]) as renderer:
    for a in args["angles"]:
        data.qpos[0] = a
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=cam)
        # the cup's mouth, drawn in blue (the geom is a closed cylinder)
        scene, R = renderer.scene, data.xmat[cup].reshape(3, 3)
        if scene.ngeom < scene.maxgeom:
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_CYLINDER,
                                np.array([r, 0.002, 0.0]), data.xpos[cup] + R[:, 2] * (half_h + 0.002),
                                R.reshape(-1), np.array([0.2, 0.4, 1.0, 1.0], np.float32))
            scene.ngeom += 1
        frames.append(renderer.render().copy())
np.save(args["out"], np.stack(frames))
"""


def render_rig(rig_cfg: RigConfig, angles, *, width: int = 320, height: int = 240,
               backends=("egl", "osmesa"), timeout_s: float = 120.0):
    """Pictures of the cup and wrist (gpsjax.rig.wrist.mj_model) at wrist angles: [A] (rad).

    MuJoCo picks its GL backend once per process (MUJOCO_GL), so each backend is
    tried in a fresh Python process, in order. Returns (frames: [A, height, width, 3]
    uint8, message) with the backend that worked, or (None, message) saying why
    none did.
    """
    angles = [float(a) for a in np.atleast_1d(np.asarray(angles, np.float64))]
    if not angles or width < 1 or height < 1:
        raise ValueError(f"render_rig wants angles and a positive size; got {len(angles)} angles, "
                         f"{width}x{height}")
    from gpsjax.rig.wrist import mjcf

    failures = []
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "frames.npy")
        args = {"mjcf": mjcf(rig_cfg), "angles": angles, "width": width,
                "height": height, "out": out, "lookat": [0.05, 0.0, 0.26], "distance": 0.7,
                "azimuth": 90.0, "elevation": -15.0}
        for backend in backends:
            env = dict(os.environ, MUJOCO_GL=backend)
            if backend == "osmesa":
                env.setdefault("PYOPENGL_PLATFORM", "osmesa")
            try:
                p = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, json.dumps(args)], env=env,
                                   capture_output=True, text=True, timeout=timeout_s)
            except subprocess.TimeoutExpired:
                failures.append(f"{backend}: timed out after {timeout_s:.0f} s")
                continue
            if p.returncode == 0 and os.path.exists(out):
                return np.load(out), f"rendered with MUJOCO_GL={backend}"
            last = (p.stderr.strip().splitlines() or ["no error message"])[-1]
            failures.append(f"{backend}: {last}")
    return None, "no OpenGL backend available, picture skipped (" + "; ".join(failures) + ")"
