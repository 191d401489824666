"""``tunnel-marl render``: one trial of each controller drawn frame by frame into a GIF or MP4.

Contract
--------
* :func:`record_frames` runs trial 0 of ``seed`` of a controller through
  :func:`tunnel_marl.evaluation.evaluate.evaluate`, whose per-tick recorder draws the tunnel
  with :func:`tunnel_marl.envs.render.render_rgb` (the PettingZoo env's ``rgb_array``
  frames: robots coloured by mode, a dark dot when carrying pellets, a red outline while
  touching another robot, i.e. in a jam) at ticks ``start + every``, ``start + 2 every``, ...
  up to ``end``: ``(end - start) // every`` frames. Above each panel a caption band gives the
  controller, the clock (h:mm:ss of robot time), the tunnel length, the mass on the scale
  and a scale bar of 1 BL.
* :func:`render_video` stacks the panels of several controllers (same seed, so the same
  random streams) above a legend of the modes and writes them with imageio: ``.gif``
  (imageio's Pillow plugin, looping) or ``.mp4`` (needs ``imageio-ffmpeg``), atomically
  (:func:`tunnel_marl.util.outputs.atomic_path`).
* :func:`check_render` checks every input before any simulation: the suffix, a file that can
  be written (:func:`tunnel_marl.util.outputs.check_out_file`: not a directory, in an existing
  directory that accepts a new file), ``fps`` in :data:`FPS_RANGE`, ``every`` >= 1, a window
  inside the trial, at most :data:`MAX_FRAMES` frames and their memory
  (:func:`tunnel_marl.model.limits.check_memory`). Each error is a one-line ``ValueError``
  naming the flag.
* imageio is imported only when a file is written (the ``render`` extra), so
  ``import tunnel_marl`` does not need it.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..envs.render import MODE_COLORS, pixels_per_bl, render_rgb
from ..model.core import TunnelState
from ..model.limits import check_memory
from ..model.params import TunnelParams
from ..model.spaces import Mode
from ..util.outputs import atomic_path, check_out_file
from ..util.units import SECONDS_PER_HOUR
from .evaluate import evaluate

__all__ = ["SUFFIXES", "MAX_FRAMES", "FPS_RANGE", "WIDTH", "HEIGHT", "CAPTION_H", "check_render",
           "frame_ticks", "record_frames", "legend", "render_video", "write_video"]

SUFFIXES: tuple[str, ...] = (".gif", ".mp4")
"""The files ``render`` writes."""
MAX_FRAMES = 3_000
"""Most frames one video may hold (4 minutes at 12 frames per second)."""
FPS_RANGE = (0.1, 50.0)
"""Allowed ``--fps``. A GIF stores each frame's delay in whole hundredths of a second and viewers
stretch delays under 2 hundredths to 10, so no GIF plays faster than 50 frames per second (a
higher rate would come out slower, or be silently rounded); at the other end, one frame per 10 s
is a slide show (``--every`` shows more robot time per frame instead). MP4 has the same range, so
that one video plays alike in both formats."""
WIDTH, HEIGHT = 640, 160
"""Pixels of one panel (:func:`render_rgb`)."""
CAPTION_H = 18
"""Pixels of the caption band above each panel."""
_TEXT = (20, 20, 20)
_BAND = (255, 255, 255)


def frame_ticks(params: TunnelParams, start_s: float, end_s: float, every: int) -> np.ndarray:
    """(F,) int64, the ticks drawn: ``start + every``, ``start + 2 every``, ... up to the window's end."""
    start, end = (int(math.ceil(t / params.dt - 1e-9)) for t in (start_s, end_s))
    return np.arange(start + every, end + 1, every, dtype=np.int64)


def check_render(out: str | Path, params: TunnelParams, start_s: float, end_s: float, fps: float,
                 every: int, panels: int) -> Path:
    """``out`` as a path, after checking every input of a video (module docstring)."""
    path = Path(out)
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--out {out}: the file must end in {' or '.join(SUFFIXES)}")
    check_out_file(path)
    if path.suffix.lower() == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise ValueError("--out .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); write a .gif instead")
    low, high = FPS_RANGE
    if not (math.isfinite(fps) and low <= fps <= high):
        raise ValueError(f"--fps must be in [{low:g}, {high:g}] frames per second, got {fps:g} "
                         f"(a GIF plays at most {high:g}; raise --every to show more robot time per frame)")
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"--every must be a whole number of ticks >= 1, got {every!r}")
    if not (math.isfinite(start_s) and 0.0 <= start_s < end_s <= params.trial_duration + 1e-9):
        raise ValueError(f"the window [{start_s:g}, {end_s:g}] s must lie in the trial "
                         f"[0, {params.trial_duration:g}] s (--start, --seconds/--hours)")
    n = frame_ticks(params, start_s, end_s, every).size
    if n == 0:
        raise ValueError(f"the window of {end_s - start_s:g} s holds no frame at --every {every} "
                         f"(ticks of {params.dt:g} s); show more time or draw more often")
    if n > MAX_FRAMES:
        raise ValueError(f"{n} frames is more than {MAX_FRAMES}; show less time or raise --every")
    check_memory(2 * n * panels * (HEIGHT + CAPTION_H) * WIDTH * 3, f"{n} frames of {panels} panel(s)")
    return path


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _draw_text(img: np.ndarray, lines: Sequence[tuple[int, int, str]]) -> np.ndarray:
    """``img`` with each ``(x, y, text)`` written on it (Pillow's default font)."""
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    for x, y, text in lines:
        draw.text((x, y), text, fill=_TEXT)
    return np.asarray(pil)


def caption(label: str, params: TunnelParams, state: TunnelState, row: int = 0) -> np.ndarray:
    """(CAPTION_H, WIDTH, 3) uint8: the controller, the clock, the length, the mass and a 1 BL bar."""
    band = np.empty((CAPTION_H, WIDTH, 3), np.uint8)
    band[:] = _BAND
    length, t, mass = float(state.length[row]), float(state.t[row]), float(state.mass[row])
    bar = pixels_per_bl(length, WIDTH)
    x1 = WIDTH - 8
    band[CAPTION_H // 2 - 1:CAPTION_H // 2 + 1, int(x1 - bar):x1] = _TEXT
    band[CAPTION_H // 2 - 4:CAPTION_H // 2 + 4, [int(x1 - bar), x1 - 1]] = _TEXT
    text = f"{label}   t = {_clock(t)}   tunnel {length:.1f} BL   {mass:.0f} g on the scale"
    return _draw_text(band, [(4, 3, text), (int(x1 - bar) - 34, 3, "1 BL")])


def legend(width: int = WIDTH) -> np.ndarray:
    """Two rows naming the colour of each mode and the marks for carrying and for contact."""
    rows, per_row = 2, 6
    cell = width // per_row
    img = np.empty((rows * 16 + 4, width, 3), np.uint8)
    img[:] = _BAND
    items: list[tuple[tuple[int, int, int] | None, str]] = [
        (MODE_COLORS[m], m.name.lower().replace("_", " ")) for m in Mode]
    items += [(None, "red edge: contact"), ((20, 20, 20), "dot: carrying")]
    texts = []
    for i, (color, name) in enumerate(items):
        r, c = divmod(i, per_row)
        x, y = c * cell + 4, r * 16 + 4
        if color is None:      # an outline, as robots in contact are drawn
            img[y + 1:y + 11, x:x + 10] = (220, 0, 0)
            img[y + 3:y + 9, x + 2:x + 8] = _BAND
        elif name.startswith("dot"):
            img[y + 4:y + 8, x + 3:x + 7] = color
        else:
            img[y + 1:y + 11, x:x + 10] = color
        texts.append((x + 14, y, name))
    return _draw_text(img, texts)


def record_frames(policy: Any, label: str, params: TunnelParams, seed: int, start_s: float, end_s: float,
                  every: int) -> list[np.ndarray]:
    """Frames (caption band over :func:`render_rgb`) of trial 0 of ``seed`` at :func:`frame_ticks`."""
    ticks = set(frame_ticks(params, start_s, end_s, every).tolist())
    frames: list[np.ndarray] = []

    def draw(state: TunnelState, trials: np.ndarray) -> None:
        if int(state.tick[0]) in ticks:
            frames.append(np.concatenate([caption(label, params, state),
                                          render_rgb(params, state, 0, width=WIDTH, height=HEIGHT)]))

    evaluate(policy, params, 1, seed, duration=end_s, record_every=end_s, recorder=draw)
    return frames


def render_video(out: Path, runs: Sequence[tuple[str, Any]], params: TunnelParams, seed: int, start_s: float,
                 end_s: float, fps: float, every: int) -> dict[str, Any]:
    """Record each ``(label, policy)`` of ``runs``, stack their panels over the legend, write ``out``;
    returns what was written (frames, size in pixels, seconds of robot time per frame)."""
    panels = [record_frames(policy, label, params, seed, start_s, end_s, every) for label, policy in runs]
    key = legend()
    frames = [np.concatenate([*(p[j] for p in panels), key]) for j in range(len(panels[0]))]
    write_video(out, frames, fps)
    h, w = frames[0].shape[:2]
    return {"file": str(out), "frames": len(frames), "width": w, "height": h, "fps": fps,
            "robot_seconds_per_frame": every * params.dt,
            "window_h": [start_s / SECONDS_PER_HOUR, end_s / SECONDS_PER_HOUR]}


def write_video(out: Path, frames: Sequence[np.ndarray], fps: float) -> None:
    """Write ``frames`` (each (H, W, 3) uint8) to ``out`` (.gif or .mp4) at ``fps``, atomically."""
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise ValueError("render needs imageio: pip install 'tunnel-marl[render]'") from None
    with atomic_path(out) as tmp:
        if Path(out).suffix.lower() == ".gif":
            imageio.mimsave(tmp, list(frames), duration=1000.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, list(frames), fps=fps, macro_block_size=1)
