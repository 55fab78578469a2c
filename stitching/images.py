"""Input checks and the valid-pixel masks of the two camera images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import AlignmentError

MIN_SIDE = 64
#: Grey-level standard deviation under which an image is taken as blank (uniform).
MIN_CONTRAST = 2.0


def read_image(path: str | Path) -> np.ndarray:
    """Read a BGR uint8 image from ``path``; :class:`AlignmentError` if it cannot be decoded."""
    path = Path(path)
    if not path.is_file():
        raise AlignmentError(f"cannot read image {path}: no such file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise AlignmentError(
            f"cannot read image {path}: not an image format OpenCV decodes (try JPEG or PNG)"
        )
    return image


def check_image(image: object, name: str) -> np.ndarray:
    """Return ``image`` as a contiguous (H, W, 3) uint8 BGR array or raise :class:`AlignmentError`.

    Grey (H, W) images are accepted and expanded to three channels.
    """
    if not isinstance(image, np.ndarray):
        raise AlignmentError(f"{name} image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise AlignmentError(
            f"{name} image has dtype {image.dtype}; expected uint8 BGR "
            "(convert with np.clip(img, 0, 255).astype(np.uint8))"
        )
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim != 3 or image.shape[2] != 3:
        raise AlignmentError(
            f"{name} image has shape {image.shape}; expected (height, width, 3) BGR"
        )
    h, w = image.shape[:2]
    if min(h, w) < MIN_SIDE:
        raise AlignmentError(
            f"{name} image is {w}x{h} pixels; at least {MIN_SIDE}x{MIN_SIDE} is needed"
        )
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if float(gray.std()) < MIN_CONTRAST:
        raise AlignmentError(
            f"{name} image is blank (uniform grey level {float(gray.mean()):.0f}): "
            "check that the camera is uncovered and delivering frames"
        )
    return np.ascontiguousarray(image)


def valid_mask(image: np.ndarray, dark: int = 12) -> np.ndarray:
    """Pixels that image the scene: all of them, except the black surround of a circular fisheye.

    The surround is the part of the dark (max channel < ``dark``) region connected to the image
    border; it only counts when it is large (> 3 % of the frame) and its complement is convex-ish,
    so dark scene content (a shadow at the border) does not cut holes in the mask.
    Returns an (H, W) bool array.
    """
    h, w = image.shape[:2]
    dark_pixels = (image.max(axis=2) < dark).astype(np.uint8)
    dark_pixels = cv2.morphologyEx(dark_pixels, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    count, labels = cv2.connectedComponents(dark_pixels, connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    border = border[border > 0]
    surround = np.isin(labels, border)
    if surround.mean() < 0.03:
        return np.ones((h, w), bool)
    inside = (~surround).astype(np.uint8)
    contours, _ = cv2.findContours(inside, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    largest = max(contours, key=cv2.contourArea)
    hull = cv2.convexHull(largest)
    if cv2.contourArea(largest) < 0.9 * cv2.contourArea(hull):
        return np.ones((h, w), bool)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    # Erode by two pixels: the rim of a fisheye circle is a blurred, vignetted ring.
    mask = cv2.erode(mask, np.ones((5, 5), np.uint8))
    return mask.astype(bool)


def fit_size(size: tuple[int, int], max_size: tuple[int, int]) -> tuple[int, int]:
    """``size`` (w, h) scaled down (never up) to fit ``max_size``, both sides made even by
    dropping at most one pixel (I420 video needs even sides)."""
    w, h = size
    scale = min(1.0, max_size[0] / w, max_size[1] / h)
    return max(2, int(w * scale) & ~1), max(2, int(h * scale) & ~1)
