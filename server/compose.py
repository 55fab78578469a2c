"""Frame composition in the stitching worker: output scaling, degraded mode (one camera alone
in its place on the canvas), the preview before a model exists, banners, I420 conversion."""

from __future__ import annotations

import cv2
import numpy as np

BANNER_BG = (0, 0, 170)  # BGR dark red
BANNER_FG = (255, 255, 255)


def to_output(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``frame`` at ``size``: cropped when it is at most one pixel larger (odd sides), else
    resized."""
    fh, fw = frame.shape[:2]
    w, h = size
    if w <= fw <= w + 1 and h <= fh <= h + 1:
        return frame[:h, :w]
    return to_size(frame, size)


def to_size(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` resized to ``size`` (w, h) if it is not that size already."""
    if (image.shape[1], image.shape[0]) == size:
        return image
    # INTER_AREA only where bilinear would alias (below half size); it is several times slower.
    area = size[0] * 2 <= image.shape[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if area else cv2.INTER_LINEAR)


def preview(ff: np.ndarray | None, df: np.ndarray | None, width: int) -> np.ndarray:
    """Before a model exists: the cameras one above the other (FF on top), ``width`` wide."""
    parts = []
    for image in (ff, df):
        if image is None:
            image = np.zeros((int(width * 0.75), width, 3), np.uint8)
        h = max(2, int(round(image.shape[0] * width / image.shape[1])))
        parts.append(to_size(image, (width, h)))
    return np.vstack(parts)


def blank(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    frame = np.full((h, w, 3), 24, np.uint8)
    return frame


def banner(frame: np.ndarray, text: str, top: int = 0) -> None:
    """A red band across the frame with ``text`` in white (in place, wrapped when long)."""
    h, w = frame.shape[:2]
    scale = max(0.45, min(1.2, w / 1100))
    thick = 1 if scale < 0.8 else 2
    font = cv2.FONT_HERSHEY_SIMPLEX
    lines: list[str] = []
    for para in text.split("\n"):
        line = ""
        for word in para.split():
            trial = f"{line} {word}".strip()
            if cv2.getTextSize(trial, font, scale, thick)[0][0] > w - 24 and line:
                lines.append(line)
                line = word
            else:
                line = trial
        lines.append(line)
    lines = lines[:4]
    line_h = int(cv2.getTextSize("Ag", font, scale, thick)[0][1] * 1.9) + 2
    band_h = min(h, line_h * len(lines) + 12)
    y0 = min(max(0, top), max(0, h - band_h))
    frame[y0 : y0 + band_h] = (frame[y0 : y0 + band_h] * 0.25 + np.array(BANNER_BG) * 0.75).astype(
        np.uint8
    )
    for i, line in enumerate(lines):
        (tw, _), _ = cv2.getTextSize(line, font, scale, thick)
        org = (max(8, (w - tw) // 2), y0 + 6 + line_h * (i + 1) - line_h // 4)
        cv2.putText(frame, line, org, font, scale, BANNER_FG, thick, cv2.LINE_AA)


def to_i420(frame: np.ndarray, out: np.ndarray) -> np.ndarray:
    """BGR (H, W, 3) -> I420 (H * 3 / 2, W) written into ``out``."""
    return cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_I420, dst=out)


def i420_to_bgr(i420: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(i420, cv2.COLOR_YUV2BGR_I420)
