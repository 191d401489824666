"""Drawing one tunnel of a (possibly batched) state, as text or as an RGB image.

Contract
--------
* Every function takes ``(params, state, row)``: ``state`` is a
  :class:`tunnel_marl.model.core.TunnelState` of any batch size B and ``row`` picks the
  tunnel to draw, so the same code serves the PettingZoo env (B = 1) and batch states.
* Drawing reads the state only; it never changes it. numpy only (no matplotlib).
* :data:`MODE_LETTERS` and :data:`MODE_COLORS` hold one entry per :class:`Mode`.

Text (:func:`render_ansi`): a status line, then one line of the tunnel with the
entrance on the left and the face ``#`` on the right, each robot in the tunnel drawn
as its mode letter followed by its index (``I0`` = robot 0 going in), then the robots
outside the tunnel with the same labels.

Image (:func:`render_rgb`): ``(height, width, 3)`` uint8. Left: the resting bay (top)
and the home area with the deposit bin (bottom); right of it the tunnel between two
walls, ending at the face in the soil. Robots are rectangles coloured by mode (a
dark dot: carrying pellets; a red outline: touching another robot); robot ``i``
outside the tunnel sits in slot ``i`` of the home area or the bay. A bar along the
bottom shows the elapsed fraction of the trial. The horizontal scale fits
``max(length, MIN_VIEW_BL)`` body lengths into the tunnel area, so frames keep one size.
"""

from __future__ import annotations

import math

import numpy as np

from ..model.core import TunnelState
from ..model.params import TunnelParams
from ..model.spaces import TUNNEL_MODES, Mode

MODE_LETTERS: dict[Mode, str] = {
    Mode.HOME: "H",
    Mode.RESTING: "R",
    Mode.ENTERING: "E",
    Mode.GOING_IN: "I",
    Mode.DIGGING: "D",
    Mode.EXIT_FACE: "F",
    Mode.GOING_OUT: "O",
    Mode.DUMPING: "U",
    Mode.EXIT_HOME: "X",
}
"""One letter per mode for the text view."""

MODE_COLORS: dict[Mode, tuple[int, int, int]] = {
    Mode.HOME: (70, 130, 180),       # steel blue
    Mode.RESTING: (150, 150, 150),   # grey
    Mode.ENTERING: (100, 190, 255),  # light blue
    Mode.GOING_IN: (40, 160, 60),    # green
    Mode.DIGGING: (235, 165, 0),     # orange
    Mode.EXIT_FACE: (215, 95, 25),   # dark orange
    Mode.GOING_OUT: (140, 80, 200),  # purple
    Mode.DUMPING: (200, 40, 120),    # magenta
    Mode.EXIT_HOME: (80, 80, 190),   # indigo
}
"""RGB colour of a robot in each mode for the image view."""

assert set(MODE_LETTERS) == set(Mode) and set(MODE_COLORS) == set(Mode)
assert len(set(MODE_LETTERS.values())) == len(Mode) and len(set(MODE_COLORS.values())) == len(Mode)

MIN_VIEW_BL = 8.0
"""The image always shows at least this many body lengths of tunnel."""
TEXT_CHARS_PER_BL = 4
"""Characters per body length in the text view (fewer when the tunnel is long)."""
TEXT_MAX_WIDTH = 100
"""Maximum number of characters of the tunnel line."""

_SOIL = (120, 85, 50)
_TUNNEL = (235, 220, 195)
_WALL = (60, 40, 20)
_FACE = (40, 25, 10)
_BACKGROUND = (245, 245, 245)
_BOX = (210, 210, 210)
_FRAME = (90, 90, 90)
_BIN = (110, 110, 110)
_CARRY = (20, 20, 20)
_CONTACT = (220, 0, 0)
_BAR = (60, 120, 60)


def _in_tunnel(state: TunnelState, row: int) -> np.ndarray:
    """(N,) bool: robots in the tunnel (modes going in, digging, leaving the face, going out)."""
    return np.isin(state.mode[row], np.array(TUNNEL_MODES, np.int8))


def robot_label(mode: int, index: int) -> str:
    """Text label of one robot: its mode letter and its index, e.g. ``"D1"``."""
    return f"{MODE_LETTERS[Mode(int(mode))]}{index}"


# ---------------------------------------------------------------------------
# text
# ---------------------------------------------------------------------------
def render_ansi(params: TunnelParams, state: TunnelState, row: int = 0) -> str:
    """Three lines of text describing tunnel ``row`` (see the module docstring)."""
    row = int(row)
    n = state.n_robots
    length = float(state.length[row])
    mode, x = state.mode[row], state.x[row]
    inside = _in_tunnel(state, row)

    scale = min(float(TEXT_CHARS_PER_BL), TEXT_MAX_WIDTH / max(length, 1e-9))
    width = max(int(math.ceil(length * scale)), 2)
    cells = ["."] * width
    # Draw robots from the entrance to the face so that a robot further in wins overlaps.
    for i in sorted(np.flatnonzero(inside), key=lambda k: (x[k], k)):
        label = robot_label(mode[i], int(i))
        start = int(np.clip(round((x[i] - 0.5) * scale), 0, max(width - len(label), 0)))
        for k, ch in enumerate(label):
            if start + k < width:
                cells[start + k] = ch
    status = (f"t={float(state.t[row]):8.1f} s ({float(state.t[row]) / params.trial_duration:5.1%})  "
              f"L={length:6.2f} BL  mass={float(state.mass[row]):8.1f} g  robots={n}")
    tunnel = "home |" + "".join(cells) + "# face"
    outside = [int(i) for i in np.flatnonzero(~inside)]
    outside_text = " ".join(f"{robot_label(mode[i], i)}({Mode(int(mode[i])).name.lower()})"
                            for i in outside) or "-"
    return "\n".join([status, tunnel, f"outside: {outside_text}"])


# ---------------------------------------------------------------------------
# image
# ---------------------------------------------------------------------------
def _fill(img: np.ndarray, y0: float, y1: float, x0: float, x1: float,
          color: tuple[int, int, int]) -> None:
    """Fill the pixel rectangle [y0, y1) x [x0, x1), clipped to the image."""
    h, w = img.shape[:2]
    a, b = int(np.clip(round(y0), 0, h)), int(np.clip(round(y1), 0, h))
    c, d = int(np.clip(round(x0), 0, w)), int(np.clip(round(x1), 0, w))
    if a < b and c < d:
        img[a:b, c:d] = color


def _outline(img: np.ndarray, y0: float, y1: float, x0: float, x1: float,
             color: tuple[int, int, int], t: int = 1) -> None:
    _fill(img, y0, y0 + t, x0, x1, color)
    _fill(img, y1 - t, y1, x0, x1, color)
    _fill(img, y0, y1, x0, x0 + t, color)
    _fill(img, y0, y1, x1 - t, x1, color)


def _robot(img: np.ndarray, y0: float, y1: float, x0: float, x1: float, mode: int,
           carrying: bool, contact: bool) -> None:
    """One robot as a rectangle coloured by mode, with carrying and contact marks."""
    _fill(img, y0, y1, x0 + 1, x1 - 1, MODE_COLORS[Mode(int(mode))])
    if carrying:
        cy, cx, r = (y0 + y1) / 2, (x0 + x1) / 2, max(min(y1 - y0, x1 - x0) / 5, 1)
        _fill(img, cy - r, cy + r, cx - r, cx + r, _CARRY)
    if contact:
        _outline(img, y0, y1, x0 + 1, x1 - 1, _CONTACT, t=2)


def _slots(img: np.ndarray, box: tuple[int, int, int, int], robots: list[int], n: int,
           state: TunnelState, row: int) -> None:
    """Draw robots outside the tunnel in a box; robot i in slot i of n slots."""
    y0, y1, x0, x1 = box
    slot = (x1 - x0 - 4) / n
    size = min(slot, y1 - y0 - 8, 24.0)
    for i in robots:
        left = x0 + 2 + i * slot + (slot - size) / 2
        top = (y0 + y1 - size) / 2
        _robot(img, top, top + size, left, left + size, state.mode[row, i],
               bool(state.carrying[row, i]), False)


def render_rgb(params: TunnelParams, state: TunnelState, row: int = 0, *,
               width: int = 640, height: int = 160) -> np.ndarray:
    """Image of tunnel ``row``: ``(height, width, 3)`` uint8 (see the module docstring)."""
    row = int(row)
    if width < 200 or height < 80:
        raise ValueError(f"image must be at least 200 x 80 pixels, got {width} x {height}")
    n = state.n_robots
    img = np.empty((height, width, 3), np.uint8)
    img[:] = _BACKGROUND

    # Layout, in pixels.
    margin = 6
    home_x1 = int(width * 0.18)
    bar_h = max(height // 32, 3)
    bottom = height - bar_h - 2 * margin
    bay = (margin, int(bottom * 0.35), margin, home_x1)
    home = (int(bottom * 0.35) + margin, bottom + margin, margin, home_x1)
    tunnel_y = (home[0] + home[1]) / 2
    half = min((home[1] - home[0]) * 0.3, height * 0.15)
    t_x0, t_x1 = home_x1 + margin, width - margin
    length = float(state.length[row])
    px_per_bl = (t_x1 - t_x0) / max(length, MIN_VIEW_BL)
    face_x = t_x0 + length * px_per_bl

    # Soil around the tunnel, the tunnel itself, its walls and the face.
    _fill(img, bay[0], home[1], t_x0, t_x1, _SOIL)
    _fill(img, tunnel_y - half, tunnel_y + half, home_x1, face_x, _TUNNEL)  # from the home area
    _fill(img, tunnel_y - half - 3, tunnel_y - half, t_x0, face_x, _WALL)
    _fill(img, tunnel_y + half, tunnel_y + half + 3, t_x0, face_x, _WALL)
    _fill(img, tunnel_y - half - 3, tunnel_y + half + 3, face_x, face_x + 4, _FACE)

    # Resting bay and home area with the deposit bin.
    for box in (bay, home):
        _fill(img, *box, _BOX)
        _outline(img, *box, _FRAME)
    _fill(img, home[1] - 12, home[1] - 2, home[2] + 4, home[2] + 28, _BIN)

    # Robots in the tunnel: 1 BL long, 2/3 of the tunnel's width (1.5 BL) wide.
    inside = _in_tunnel(state, row)
    body = half * 2 / 1.5
    for i in np.flatnonzero(inside):
        xc = t_x0 + float(state.x[row, i]) * px_per_bl
        _robot(img, tunnel_y - body / 2, tunnel_y + body / 2, xc - px_per_bl / 2, xc + px_per_bl / 2,
               state.mode[row, i], bool(state.carrying[row, i]), bool(state.contact[row, i]))

    # Robots outside: resting ones in the bay, the others in the home area.
    outside = [int(i) for i in np.flatnonzero(~inside)]
    resting = [i for i in outside if state.mode[row, i] == Mode.RESTING]
    _slots(img, bay, resting, n, state, row)
    _slots(img, home, [i for i in outside if i not in resting], n, state, row)

    # Elapsed fraction of the trial.
    frac = min(float(state.t[row]) / params.trial_duration, 1.0)
    _fill(img, height - margin - bar_h, height - margin, margin, margin + frac * (width - 2 * margin), _BAR)
    return img
