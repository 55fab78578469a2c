"""The opt-in latency probe: each frame's capture time, stamped as a small black-and-white code
in the frame's top-left corner, so that the page (``web/js/latency.js``) or a test can read it
back from the displayed frame and report the capture-to-display latency.

The code is a grid of ``COLS x ROWS`` cells of ``CELL`` pixels on a white quiet zone of
``MARGIN`` pixels: 32 bits of the capture time in milliseconds (``time.time() * 1000`` modulo
2**32, least significant bit first, row by row), then an 8-bit check. Cells are large so that
the code survives video compression. Keep this file and ``web/js/latency.js`` in step.
"""

from __future__ import annotations

import numpy as np

CELL = 8
COLS = 10
ROWS = 4
MARGIN = 4
TIME_BITS = 32
CHECK_BITS = 8
CHECK_XOR = 0xA5
#: (width, height) of the stamped corner, quiet zone included.
SIZE = (COLS * CELL + 2 * MARGIN, ROWS * CELL + 2 * MARGIN)


def _check(value: int) -> int:
    b = value.to_bytes(4, "little")
    return (sum(b) & 0xFF) ^ CHECK_XOR


def encode_bits(t_ms: int) -> list[int]:
    value = int(t_ms) % (1 << TIME_BITS)
    word = value | (_check(value) << TIME_BITS)
    return [(word >> i) & 1 for i in range(TIME_BITS + CHECK_BITS)]


def stamp(image: np.ndarray, t_ms: float) -> None:
    """Draw the code for ``t_ms`` into ``image`` (H, W, 3 or H, W uint8) in place."""
    w, h = SIZE
    if image.shape[0] < h or image.shape[1] < w:
        return
    image[:h, :w] = 255
    for i, bit in enumerate(encode_bits(int(t_ms))):
        if not bit:
            r, c = divmod(i, COLS)
            y, x = MARGIN + r * CELL, MARGIN + c * CELL
            image[y : y + CELL, x : x + CELL] = 0


def decode(image: np.ndarray) -> int | None:
    """The stamped time (ms modulo 2**32) read from ``image`` (BGR or grey), or None when the
    corner holds no valid code."""
    w, h = SIZE
    if image.shape[0] < h or image.shape[1] < w:
        return None
    grey = image[:h, :w].astype(np.float32)
    if grey.ndim == 3:
        grey = grey.mean(axis=2)
    c0, c1 = CELL // 4, CELL - CELL // 4
    word = 0
    for i in range(TIME_BITS + CHECK_BITS):
        r, c = divmod(i, COLS)
        y, x = MARGIN + r * CELL, MARGIN + c * CELL
        if grey[y + c0 : y + c1, x + c0 : x + c1].mean() >= 128:
            word |= 1 << i
    value = word & ((1 << TIME_BITS) - 1)
    if (word >> TIME_BITS) != _check(value):
        return None
    return value


def latency_ms(stamped: int, now_ms: float) -> float:
    """``now_ms - stamped`` with the modulo-2**32 wrap undone."""
    diff = (int(now_ms) - stamped) % (1 << TIME_BITS)
    if diff > 1 << (TIME_BITS - 1):
        diff -= 1 << TIME_BITS
    return float(diff) + (now_ms - int(now_ms))


def stamp_i420(i420: np.ndarray, size: tuple[int, int], t_ms: float) -> None:
    """:func:`stamp` into an I420 frame ((H * 3 / 2, W) uint8) in place: the code in the luma
    plane, neutral chroma under it."""
    w, h = size
    cw, ch = SIZE
    if h < ch or w < cw:
        return
    flat = i420.reshape(-1)
    stamp(flat[: w * h].reshape(h, w), t_ms)
    q = (w // 2) * (h // 2)
    for start in (w * h, w * h + q):
        plane = flat[start : start + q].reshape(h // 2, w // 2)
        plane[: ch // 2, : cw // 2] = 128
