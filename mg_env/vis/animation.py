"""A short animation of one grasp trial (approach, close, squeeze, lift or pull) from recorded poses.

    env = gymnasium.make("MultiGrasp-Allegro-v0", record=True)
    env.reset(seed=0, options={"object": "cylinder_6x12cm"})
    _, _, _, _, info = env.step(grasp)
    save_trial_gif(env.unwrapped.spec_hand, env.unwrapped.asset, env.unwrapped.last_trajectory,
                   "trial.gif", result=info["failure"] or "success")

A trajectory is what the env records at its control rate: a list of frames
`{"t": seconds, "phase": str, "object": 4x4 world pose, "links": {link name: 4x4 world pose}}`.
Each picture is a shaded render (mg_env.vis.render) of those poses, with the contacts of that moment,
seen from one fixed camera that frames the hand and the object while the object stays near where
it started (`camera_bounds`): a lift stays in the picture, an object pulled or knocked far away
leaves it, the way it left the hand.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from . import render as R
from ..hands import HandSpec

MAX_FRAMES = 60  # pictures per animation (frames are picked evenly in time): ~4 s at 15 fps
FPS = 15
HOLD_LAST_S = 1.5  # the last picture stays this long, so the outcome can be read
CAMERA_REACH = 2.0  # frames whose object moved more than this x the scene radius are not framed


def pick_frames(frames: list[dict], max_frames: int = MAX_FRAMES) -> list[dict]:
    """At most `max_frames` frames, evenly spaced, always with the first and the last."""
    if len(frames) <= max_frames:
        return list(frames)
    idx = np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(int))
    return [frames[i] for i in idx]


def check_frames(frames) -> None:
    """A clear error for anything but a non-empty list of recorded frames."""
    if not isinstance(frames, (list, tuple)) or not frames:
        raise ValueError("frames must be a non-empty list (env.unwrapped.last_trajectory after a step "
                         "with record=True)")
    for key in ("t", "phase", "object", "links"):
        if key not in frames[0]:
            raise ValueError(f"frames[0] has no {key!r}; a frame is {{'t', 'phase', 'object', 'links'}}")


def trial_scenes(spec: HandSpec, asset, frames: list[dict], contacts: bool = True) -> list[R.Scene]:
    """One scene per frame: the object at its recorded pose, the hand at its recorded link poses."""
    out = []
    for f in frames:
        links = {k: np.asarray(v, dtype=np.float64) for k, v in f["links"].items()}
        out.append(R.grasp_scene(spec, asset=asset, link_poses=links,
                                 object_pose=np.asarray(f["object"], dtype=np.float64), contacts=contacts))
    return out


def camera_bounds(frames: list[dict], scenes: list[R.Scene], reach: float = CAMERA_REACH) -> np.ndarray:
    """What the fixed camera frames: every frame whose object is within `reach` x the first
    scene's radius of where it started (a lift stays in the picture, an object knocked or pulled
    far away leaves it)."""
    b0 = scenes[0].bounds()
    r0 = float(np.linalg.norm(b0[1] - b0[0])) / 2
    o0 = np.asarray(frames[0]["object"])[:3, 3]
    near = [s.bounds() for f, s in zip(frames, scenes)
            if np.linalg.norm(np.asarray(f["object"])[:3, 3] - o0) <= reach * r0]
    b = np.stack(near)
    return np.stack([b[:, 0].min(0), b[:, 1].max(0)])


def render_trial(spec: HandSpec, asset, frames: list[dict], size: tuple[int, int] = (420, 420),
                 max_frames: int = MAX_FRAMES, title: str = "", result: str = "",
                 contacts: bool = True) -> list[np.ndarray]:
    """Pictures of the trial (H, W, 3 uint8), one fixed camera; `result` is written on the last
    (green when it starts with "success", else red)."""
    check_frames(frames)
    frames = pick_frames(frames, max_frames)
    scenes = trial_scenes(spec, asset, frames, contacts)
    bounds = camera_bounds(frames, scenes)
    wrist = np.asarray(frames[0]["links"][spec.tree.root])
    _, elev, azim = R.views_for(spec, wrist)[0]
    legend: dict[str, str] = {}
    for s in scenes:  # one legend for the whole animation: parts, then every finger that ever touched
        legend.update(s.legend)
    title = title or f"{spec.title} on {asset.object_id}"
    pictures = []
    for k, (f, s) in enumerate(zip(frames, scenes)):
        img = R.render_view(s, elev, azim, size, bounds=bounds)
        caption = f"{f['phase']}  t = {float(f['t']):.2f} s"
        note = result if k == len(frames) - 1 else ""
        colour = (20, 120, 40) if note.lower().startswith("success") else (170, 30, 30)
        pictures.append(R.annotate(img, title, legend, caption, note, colour))
    return pictures


def save_gif(pictures: list[np.ndarray], path: str | Path, fps: int = FPS, hold_last_s: float = HOLD_LAST_S) -> Path:
    """Write pictures as a looping GIF (one shared adaptive palette per picture, via Pillow)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ims = [Image.fromarray(p).convert("P", palette=Image.Palette.ADAPTIVE, colors=128) for p in pictures]
    durations = [int(1000 / fps)] * len(ims)
    durations[-1] = int(1000 * hold_last_s)
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=durations, loop=0, optimize=True)
    return path


def save_trial_gif(spec: HandSpec, asset, frames: list[dict], path: str | Path, result: str = "",
                   size: tuple[int, int] = (420, 420), max_frames: int = MAX_FRAMES, fps: int = FPS,
                   title: str = "") -> Path:
    """Render a recorded trial and write it as a GIF at `path`."""
    return save_gif(render_trial(spec, asset, frames, size, max_frames, title, result), path, fps)
