"""An animation of pours: what the policy does with the cup, step by step.

One column per fill (three by default), one frame per control step (T + 1 frames):

- the cup at its tilt: a MuJoCo render of the wrist and cup where a GL backend exists
  (``render="auto"`` or ``"mujoco"``; ``gpsjax.rig.render.render_rig``), otherwise a
  drawn 2-D section of the cup about its hinge with the water in it (the area of the
  water in the section is the cup's grams over its capacity; the surface is level, and
  never above the lip) and the stream while the cup pours;
- the true grams poured (bowl + in flight) against the delayed, quantized scale reading,
  and the target;
- the commands (wrist velocity, rad/s).

:func:`animate_pours` draws rollouts already made (e.g. experiments/evaluate.py's);
:func:`animate_policy` rolls a trained policy out first. Both write a GIF (matplotlib's
PillowWriter) or, where ffmpeg is installed, an MP4, chosen by the path's suffix.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np
from matplotlib.figure import Figure

from gpsjax.config import RigConfig, TaskConfig

RENDER_MODES = ("auto", "mujoco", "draw")


# ----------------------------------------------------------------------------- the drawn cup


def rotate(points, angle: float):
    """points: [..., 2] (x, y) in the cup's frame (hinge at the origin, axis along +y) ->
    the world frame of a wrist tilted by angle (rad), the lip turning to +x: [..., 2]."""
    c, s = math.cos(angle), math.sin(angle)
    p = np.asarray(points, np.float64)
    return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], axis=-1)


def cup_section(angle: float, radius: float, height: float):
    """The cup's section in the world: [4, 2] corners (bottom left, bottom right, lip right,
    lip left), the hinge at mid-height on the axis (as the rig's wrist holds it)."""
    r, h = radius, height / 2
    return rotate([[-r, -h], [r, -h], [r, h], [-r, h]], angle)


def clip_below(poly, level: float):
    """The part of a convex polygon poly: [P, 2] with y <= level -> [Q, 2] (Q may be 0)."""
    out = []
    P = len(poly)
    for i in range(P):
        a, b = poly[i], poly[(i + 1) % P]
        ina, inb = a[1] <= level, b[1] <= level
        if ina:
            out.append(a)
        if ina != inb:
            w = (level - a[1]) / (b[1] - a[1])
            out.append(a + w * (b - a))
    return np.asarray(out, np.float64).reshape(-1, 2)


def polygon_area(poly) -> float:
    """Shoelace area of poly: [P, 2] (0 for fewer than 3 points)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def water_section(angle: float, cup_g: float, radius: float, height: float):
    """The water in the drawn section: [Q, 2] (Q = 0: none), level, with area / section area
    = cup_g / capacity (pi R^2 H), the level no higher than the lower lip corner (bisection)."""
    cup = cup_section(angle, radius, height)
    frac = min(max(cup_g / (math.pi * radius**2 * height), 0.0), 1.0)
    want = frac * polygon_area(cup)
    lo, hi = cup[:, 1].min(), min(cup[2, 1], cup[3, 1])  # the lip's lower corner caps the surface
    if polygon_area(clip_below(cup, hi)) > want:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if polygon_area(clip_below(cup, mid)) < want else (lo, mid)
    water = clip_below(cup, hi)
    return water if polygon_area(water) > 1e-12 * polygon_area(cup) else np.zeros((0, 2))


def _draw_cup(ax, angle, cup_g, pouring, rig_cfg: RigConfig):
    R, H = rig_cfg.cup_radius_cm, rig_cfg.cup_height_cm
    cup = cup_section(angle, R, H)
    water = water_section(angle, cup_g, R, H)
    ax.fill(*cup.T, facecolor="0.92", edgecolor="0.2", lw=1.5)
    if len(water) >= 3:
        ax.fill(*water.T, facecolor="tab:blue", alpha=0.75, lw=0)
    lip = cup[2] if cup[2, 1] <= cup[3, 1] else cup[3]
    if pouring:
        ax.plot([lip[0], lip[0]], [lip[1], -1.6 * H], color="tab:blue", lw=2, alpha=0.8)
    ax.plot([0], [0], "k.", ms=4)  # the hinge
    lim = 1.7 * math.hypot(R, H / 2)
    ax.set(xlim=(-lim, lim), ylim=(-1.6 * H, lim), aspect="equal")
    ax.set_xticks([]), ax.set_yticks([])


# ----------------------------------------------------------------------------- the animation


def _as_numpy(rollouts) -> dict:
    """The fields the animation needs from a Rollout (or dict) with leading [F]."""
    get = (lambda k: rollouts[k]) if isinstance(rollouts, dict) else (lambda k: getattr(rollouts, k))
    out = {k: np.asarray(get(k), np.float64) for k in ("S", "U", "poured", "angle", "cup_g")}
    F, T1 = out["angle"].shape
    if out["S"].shape[:2] != (F, T1) or out["U"].shape[:2] != (F, T1 - 1) or out["poured"].shape != (F, T1):
        raise ValueError(f"rollouts must be [F, T+1, ...] (S, poured, angle, cup_g) and [F, T, ...] (U); "
                         f"got S {out['S'].shape}, U {out['U'].shape}, angle {out['angle'].shape}")
    return out


def _writer(path: Path, fps: float):
    from matplotlib import animation

    suffix = path.suffix.lower()
    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)
    if suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(f"{path}: MP4 needs ffmpeg, which matplotlib does not find; write a .gif")
        return animation.FFMpegWriter(fps=fps)
    raise ValueError(f"{path}: the animation is written as .gif or .mp4, not {suffix or 'no suffix'!r}")


def cup_frames(rig_cfg: RigConfig, angles, render: str = "auto"):
    """MuJoCo pictures for angles: [F, T+1] -> (frames [F, T+1, h, w, 3] or None, note).

    render: "auto" (a render where a GL backend exists, None otherwise), "mujoco" (a
    render or ValueError), "draw" (None: the cup is drawn).
    """
    if render not in RENDER_MODES:
        raise ValueError(f"render={render!r}: must be one of {', '.join(RENDER_MODES)}")
    if render == "draw":
        return None, "cup drawn (render='draw')"
    from gpsjax.rig.render import render_rig

    angles = np.asarray(angles, np.float64)
    frames, note = render_rig(rig_cfg, angles.reshape(-1), width=240, height=180)
    if frames is None:
        if render == "mujoco":
            raise ValueError(f"render='mujoco': {note}")
        return None, f"cup drawn: {note}"
    return frames.reshape(angles.shape + frames.shape[1:]), note


def _check_pours(r: dict, fills, frames) -> np.ndarray:
    """fills as [F] float64, after checking fills and frames against the rollouts' [F, T+1]."""
    fills = np.asarray(fills, np.float64).reshape(-1)
    F, T1 = r["angle"].shape
    if fills.shape != (F,):
        raise ValueError(f"fills: [{F}] for {F} rollouts, got {fills.shape}")
    if frames is not None and np.shape(frames)[:2] != (F, T1):
        raise ValueError(f"frames: [{F}, {T1}, h, w, 3], got {np.shape(frames)}")
    return fills


def _pour_figure(r: dict, t, reading, target: float, vmax: float, title: str):
    """The figure of F pours: 3 rows (cup, grams, command) x F columns -> (fig, axes [3, F],
    lines: per column the (true grams, scale reading, command) artists, empty until drawn)."""
    F = r["angle"].shape[0]
    fig = Figure(figsize=(3.4 * F, 7.6))
    axes = fig.subplots(3, F, squeeze=False, gridspec_kw={"height_ratios": [1.4, 1, 0.7], "hspace": 0.35})
    if title:
        fig.suptitle(title, fontsize=10)
    lines = []
    for j in range(F):
        ax = axes[1, j]
        ax.axhspan(target - 10, target + 10, color="tab:green", alpha=0.12, lw=0)
        ax.axhline(target, color="tab:green", lw=0.8, ls="--", label=f"target {target:g} g")
        true, = ax.plot([], [], color="tab:blue", lw=1.6, label="true (bowl + in flight)")
        read, = ax.step([], [], where="post", color="tab:orange", lw=1.2, label="scale reading")
        ax.set(xlim=(0, t[-1]), ylim=(-5, max(target + 20, 1.05 * max(r["poured"][j].max(), reading[j].max()))))
        if j == 0:
            ax.set_ylabel("grams poured")
            ax.legend(fontsize=7, loc="upper left")
        ax = axes[2, j]
        cmd, = ax.step([], [], where="post", color="tab:purple", lw=1.2)
        ax.axhline(0, color="k", lw=0.5)
        ax.set(xlim=(0, t[-1]), ylim=(-1.1 * vmax, 1.1 * vmax), xlabel="t (s)")
        if j == 0:
            ax.set_ylabel("command (rad/s)")
        lines.append((true, read, cmd))
    return fig, axes, lines


def _draw_step(k: int, r: dict, fills, t, reading, axes, lines, frames, rig_cfg: RigConfig) -> None:
    """Frame k of the animation: each column's cup (drawn, or frames' picture) and its
    traces up to step k."""
    T1 = r["angle"].shape[1]
    for j in range(len(fills)):
        ax = axes[0, j]
        ax.clear()
        angle, cup_g = r["angle"][j, k], r["cup_g"][j, k]
        if frames is None:
            pouring = k + 1 < T1 and r["cup_g"][j, k + 1] < cup_g - 1e-6
            _draw_cup(ax, angle, cup_g, pouring, rig_cfg)
        else:
            ax.imshow(frames[j][k])
            ax.set_xticks([]), ax.set_yticks([])
        ax.set_title(f"fill {fills[j]:.0f} g · t = {t[k]:.1f} s\ntilt {math.degrees(angle):.0f}°, "
                     f"{cup_g:.0f} g in the cup", fontsize=9)
        true, read, cmd = lines[j]
        true.set_data(t[:k + 1], r["poured"][j, :k + 1])
        read.set_data(t[:k + 1], reading[j, :k + 1])
        u = r["U"][j, :k, 0]
        cmd.set_data(t[:k + 1], np.concatenate([u, u[-1:]]) if k else [])


def animate_pours(rollouts, fills, path, rig_cfg: RigConfig, task_cfg: TaskConfig, *,
                  fps: Optional[float] = None, frames=None, title: str = "", dpi: int = 72) -> Path:
    """Write an animation of F pours to path (.gif, or .mp4 with ffmpeg) -> path.

    rollouts: a gpsjax.rig.rig.Rollout (or a dict of its fields) with leading [F]: S
    [F, T+1, 4], U [F, T, 1], poured, angle, cup_g [F, T+1]; fills: [F] grams. One frame
    per control step: T + 1 frames, at fps (default twice the control rate, i.e. twice
    real time). frames: MuJoCo pictures [F, T+1, h, w, 3] (:func:`cup_frames`) shown instead
    of the drawn cup, or None.
    """
    r = _as_numpy(rollouts)
    fills = _check_pours(r, fills, frames)
    path = Path(path)
    writer = _writer(path, fps or 2.0 * task_cfg.rate_hz)
    T1 = r["angle"].shape[1]
    t = np.arange(T1) * task_cfg.dt
    reading = task_cfg.target_g - r["S"][:, :, 1]  # the observation's "remaining" is target - reading
    fig, axes, lines = _pour_figure(r, t, reading, task_cfg.target_g, rig_cfg.max_velocity, title)
    with writer.saving(fig, str(path), dpi):
        for k in range(T1):
            _draw_step(k, r, fills, t, reading, axes, lines, frames, rig_cfg)
            writer.grab_frame()
    return path


def default_fills(task_cfg: TaskConfig, count: int = 3) -> np.ndarray:
    """count fills evenly over the task's [fill_min_g, fill_max_g]: [count]."""
    return np.linspace(task_cfg.fill_min_g, task_cfg.fill_max_g, count)


def animate_policy(policy, path, *, fills=None, rig_cfg: Optional[RigConfig] = None,
                   task_cfg: Optional[TaskConfig] = None, seed: int = 0, render: str = "auto",
                   fps: Optional[float] = None) -> tuple[Path, str]:
    """Roll a trained policy (gpsjax.trained.TrainedPolicy) out on fills (default: three,
    the task's smallest, middle and largest) and animate the pours -> (path, note on the
    cup's picture). rig_cfg, task_cfg: default the policy's own; seed: the rig keys'
    (gpsjax.evaluate.draw_keys, draw 0)."""
    from gpsjax.evaluate import draw_keys, rollout_controllers
    from gpsjax.rig.rig import make_rig

    rig_cfg, task_cfg = rig_cfg or policy.rig_cfg, task_cfg or policy.task_cfg
    fills = default_fills(task_cfg) if fills is None else np.asarray(fills, np.float64).reshape(-1)
    if render not in RENDER_MODES:  # before the rollouts are compiled
        raise ValueError(f"render={render!r}: must be one of {', '.join(RENDER_MODES)}")
    r = rollout_controllers(make_rig(rig_cfg, task_cfg), [policy], fills,
                            draw_keys(seed, 1, len(fills)))
    one = type(r)(*(np.asarray(a)[0, 0] for a in r))  # [F, ...]
    frames, note = cup_frames(rig_cfg, one.angle, render)
    it = getattr(policy, "iteration", None)
    title = f"GPS policy{f' after iteration {it}' if it is not None else ''}, history n = {policy.history}"
    return animate_pours(one, fills, path, rig_cfg, task_cfg, fps=fps, frames=frames, title=title), note


def animate_run(run_dir, seed: int = 0, path=None, *, render: str = "auto", **kw) -> tuple[Path, str]:
    """The pour animation of a run's final policy (gpsjax.trained.load_policy(run_dir, seed)) on
    its task's smallest, middle and largest fill -> (path, note); path defaults to
    run_dir/pour.gif. kw: see :func:`animate_policy`."""
    from gpsjax.trained import load_policy

    path = Path(run_dir) / "pour.gif" if path is None else path
    return animate_policy(load_policy(run_dir, seed), path, render=render, **kw)
