"""Drawing: the agent's 84x84 grayscale frames and the people's rgb_array picture.

Observation frames show only the ball (255) and the two paddles (170) on black; the layer is
never drawn (the agent must infer the medium from the ball's behaviour, the paper's POMDP
point). The field (1.0 x aspect_ratio) is squeezed into 84x84, as Atari preprocessing squeezes
its 210x160 screen. A frame is three filled rectangles of fixed size, so the envs draw into a
zeroed frame instead of rendering a scene: the single env writes three slices, the vector env
one fancy-index assignment for all K frames. Both derive the rectangles from ``rect_origin``
(same formula, same rounding), so their frames are identical.

The rgb_array picture (400 px wide, like the paper's 400x300 window) shades the layer by its
current speed and prints the score with 3x5 bitmap digits. It is drawn from scratch and is not
meant for the training hot path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apex_pong.envs.params import BALL_RADIUS, PADDLE_INSET, PADDLE_THICKNESS, Geometry

OBS_SIZE = 84
BALL_VALUE = 255
PADDLE_VALUE = 170


@dataclass(frozen=True)
class PixelLayout:
    """Fixed rectangle sizes and scales for 84x84 frames."""

    sx: float  # pixels per unit of x
    sy: float  # pixels per unit of y
    ball_w: int
    ball_h: int
    paddle_w: int
    paddle_h: int
    half_h: float  # paddle half height (field units)
    left_col: int  # first column of each paddle
    right_col: int
    ball_offsets: np.ndarray  # flat offsets of a ball rectangle from its top-left pixel
    paddle_offsets: np.ndarray

    @classmethod
    def from_geometry(cls, g: Geometry, paddle_height: float, size: int = OBS_SIZE) -> PixelLayout:
        sx = size / 1.0
        sy = size / g.height
        bw = max(2, round(2 * BALL_RADIUS * sx))
        bh = max(2, round(2 * BALL_RADIUS * sy))
        pw = max(2, round(PADDLE_THICKNESS * sx))
        ph = max(2, round(paddle_height * sy))
        left_col = min(max(int((PADDLE_INSET - PADDLE_THICKNESS) * sx), 0), size - pw)
        right_col = min(max(int((1.0 - PADDLE_INSET) * sx), 0), size - pw)

        def offsets(h: int, w: int) -> np.ndarray:
            return (np.arange(h)[:, None] * size + np.arange(w)[None, :]).ravel()

        return cls(
            sx, sy, bw, bh, pw, ph, paddle_height / 2, left_col, right_col, offsets(bh, bw), offsets(ph, pw)
        )


def rect_origin(lo: float, scale: float, extent: int, size: int = OBS_SIZE) -> int:
    """First pixel of a rectangle starting at field coordinate ``lo``, kept inside the frame."""
    p = int(lo * scale)
    return 0 if p < 0 else (size - extent if p > size - extent else p)


def rect_origin_batch(lo: np.ndarray, scale: float, extent: int, size: int = OBS_SIZE) -> np.ndarray:
    """``rect_origin`` on arrays (truncation towards zero, as ``int``)."""
    return np.minimum(np.maximum((lo * scale).astype(np.int64), 0), size - extent)


def draw_frame(
    frame: np.ndarray, bx: float, by: float, left_y: float, right_y: float, lay: PixelLayout
) -> None:
    """Draw ball and paddles into a zeroed ``(84, 84)`` uint8 frame."""
    r = rect_origin(by - BALL_RADIUS, lay.sy, lay.ball_h)
    c = rect_origin(bx - BALL_RADIUS, lay.sx, lay.ball_w)
    pl = rect_origin(left_y - lay.half_h, lay.sy, lay.paddle_h)
    pr = rect_origin(right_y - lay.half_h, lay.sy, lay.paddle_h)
    frame[pl : pl + lay.paddle_h, lay.left_col : lay.left_col + lay.paddle_w] = PADDLE_VALUE
    frame[pr : pr + lay.paddle_h, lay.right_col : lay.right_col + lay.paddle_w] = PADDLE_VALUE
    frame[r : r + lay.ball_h, c : c + lay.ball_w] = BALL_VALUE


def draw_frames(
    flat: np.ndarray,
    base: np.ndarray,
    bx: np.ndarray,
    by: np.ndarray,
    left_y: np.ndarray,
    right_y: np.ndarray,
    lay: PixelLayout,
) -> None:
    """Draw K frames at once. ``flat`` is a flat uint8 view of the storage and ``base[k]`` the flat
    index of frame k's top-left pixel; the frames must be zeroed already."""
    pl = rect_origin_batch(left_y - lay.half_h, lay.sy, lay.paddle_h)
    pr = rect_origin_batch(right_y - lay.half_h, lay.sy, lay.paddle_h)
    paddles = np.concatenate([base + pl * OBS_SIZE + lay.left_col, base + pr * OBS_SIZE + lay.right_col])
    flat[(paddles[:, None] + lay.paddle_offsets[None, :]).ravel()] = PADDLE_VALUE
    r = rect_origin_batch(by - BALL_RADIUS, lay.sy, lay.ball_h)
    c = rect_origin_batch(bx - BALL_RADIUS, lay.sx, lay.ball_w)
    flat[((base + r * OBS_SIZE + c)[:, None] + lay.ball_offsets[None, :]).ravel()] = BALL_VALUE


# 3x5 digit bitmaps, one string of 15 cells per digit, row by row.
_DIGITS = [
    "111101101101111",
    "010110010010111",
    "111001111100111",
    "111001111001111",
    "101101111001001",
    "111100111001111",
    "111100111101111",
    "111001001001001",
    "111101111101111",
    "111101111001111",
]
DIGIT_BITMAPS = np.array([[c == "1" for c in d] for d in _DIGITS], dtype=bool).reshape(10, 5, 3)
# The letters of the label over the agent's side of the picture, in the same 3x5 cells.
_LETTERS = {
    "A": "010101111101101",
    "G": "111100101101111",
    "E": "111100111100111",
    "N": "110101101101101",
    "T": "111010010010010",
}
LETTER_BITMAPS = {k: np.array([c == "1" for c in v], dtype=bool).reshape(5, 3) for k, v in _LETTERS.items()}
AGENT_COLOR = (110, 230, 110)  # the agent's (right) paddle, score and label
OPPONENT_COLOR = (230, 120, 90)


def _draw_number(img: np.ndarray, value: int, top: int, left: int, cell: int, color: tuple) -> None:
    _draw_text(img, str(int(value)), top, left, cell, color)


def _draw_text(img: np.ndarray, text: str, top: int, left: int, cell: int, color: tuple) -> None:
    for i, ch in enumerate(text):
        bitmap = DIGIT_BITMAPS[int(ch)] if ch.isdigit() else LETTER_BITMAPS[ch]
        glyph = np.kron(bitmap, np.ones((cell, cell), dtype=bool))
        x = left + i * 4 * cell
        region = img[top : top + glyph.shape[0], x : x + glyph.shape[1]]
        region[glyph[: region.shape[0], : region.shape[1]]] = color


def render_rgb(
    g: Geometry,
    paddle_height: float,
    bx: float,
    by: float,
    left_y: float,
    right_y: float,
    medium_speed: float,
    score: tuple[int, int],
    width: int = 400,
) -> np.ndarray:
    """A ``(height, width, 3)`` uint8 picture of the field for people (layer shaded, score).

    The agent is the right paddle: it, its score and the label AGENT in the top right corner are
    green; the scripted opponent (left) and its score are orange. Observations never include
    any of this (they are drawn by ``draw_frame``/``draw_frames``)."""
    h_px = round(width * g.height)
    img = np.zeros((h_px, width, 3), dtype=np.uint8)
    img[:] = (10, 20, 40)
    s = width  # pixels per field unit on both axes
    c0, c1 = int(g.x0 * s), int(g.x1 * s)
    # Slower layers darker, faster brighter: blue intensity grows with the speed ratio.
    shade = float(np.clip(110 + 50 * np.log2(max(medium_speed, 1e-6)), 50, 220))
    img[:, c0:c1] = (20, int(shade * 0.6), int(shade))
    img[:, width // 2] = (60, 60, 80)  # centre line

    def rect(x_lo: float, x_hi: float, y_lo: float, y_hi: float, color: tuple) -> None:
        img[max(int(y_lo * s), 0) : max(int(y_hi * s), 1), max(int(x_lo * s), 0) : max(int(x_hi * s), 1)] = (
            color
        )

    half = paddle_height / 2
    rect(PADDLE_INSET - PADDLE_THICKNESS, PADDLE_INSET, left_y - half, left_y + half, OPPONENT_COLOR)
    right = 1 - PADDLE_INSET
    rect(right, right + PADDLE_THICKNESS, right_y - half, right_y + half, AGENT_COLOR)
    rect(bx - BALL_RADIUS, bx + BALL_RADIUS, by - BALL_RADIUS, by + BALL_RADIUS, (255, 255, 255))
    cell = max(2, width // 100)
    _draw_number(img, score[1], cell * 2, width // 2 - 12 * cell, cell, OPPONENT_COLOR)  # opponent
    _draw_number(img, score[0], cell * 2, width // 2 + 4 * cell, cell, AGENT_COLOR)  # agent
    label_cell = max(1, (3 * cell) // 4)  # "AGENT", left of the agent's paddle column
    _draw_text(img, "AGENT", cell * 2, int(right * s) - 21 * label_cell, label_cell, AGENT_COLOR)
    return img
