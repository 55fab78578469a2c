"""Contact sheet of the rigs: ``python -m stitching.scenes.preview out/scenes.png``.

One column per rig (FF above DF), ``columns`` rigs per row, each labelled with its name,
scene kind and overlap fraction; the true overlap is outlined in yellow in both views.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable

import cv2
import numpy as np

from .rigs import RIGS
from .truth import render_pair

__all__ = ["contact_sheet"]


def _outline(image: np.ndarray, pts: np.ndarray) -> None:
    mask = np.zeros(image.shape[:2], np.uint8)
    p = np.clip(np.rint(pts).astype(int), 0, [image.shape[1] - 1, image.shape[0] - 1])
    mask[p[:, 1], p[:, 0]] = 255
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, (0, 230, 255), 1, cv2.LINE_AA)


def contact_sheet(
    names: Iterable[str] | None = None, columns: int = 4, mark_overlap: bool = True
) -> np.ndarray:
    """BGR uint8 sheet of noise-free renders of the named rigs (all by default)."""
    tiles = []
    for name in names if names is not None else RIGS:
        rig = RIGS[name]
        pair = render_pair(rig)
        ff, df = pair.ff.copy(), pair.df.copy()
        if mark_overlap:
            _outline(ff, pair.truth_ff)
            _outline(df, pair.truth_df)
        tile = np.vstack([ff, df])
        label = f"{name}  ({rig.scene.kind}, overlap {100 * pair.overlap_fraction:.0f}%)"
        for colour, width in (((0, 0, 0), 4), ((255, 255, 255), 1)):
            cv2.putText(
                tile, label, (10, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, width, cv2.LINE_AA
            )
        tiles.append(tile)
    blank = np.zeros_like(tiles[0])
    rows = []
    for i in range(0, len(tiles), columns):
        row = tiles[i : i + columns]
        row += [blank] * (columns - len(row))
        rows.append(np.hstack(row))
    return np.vstack(rows)


if __name__ == "__main__":  # pragma: no cover
    out = sys.argv[1] if len(sys.argv) > 1 else "scenes.png"
    cv2.imwrite(out, contact_sheet())
    print(out)
