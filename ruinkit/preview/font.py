"""A 5x7 bitmap font for tile labels ("year 25"): no font files, exact pixels.

Drawing our own glyphs keeps labels identical on every machine (OpenImageIO's
``render_text`` needs a FreeType font on the system) and lets a test compare a tile's label
region with :func:`label_mask` of the expected text, without OCR.
"""

from __future__ import annotations

import numpy as np

GLYPH_W, GLYPH_H = 5, 7

_GLYPHS = {
    "0": ("01110", "10001", "10011", "10101", "11001", "10001", "01110"),
    "1": ("00100", "01100", "00100", "00100", "00100", "00100", "01110"),
    "2": ("01110", "10001", "00001", "00010", "00100", "01000", "11111"),
    "3": ("11111", "00010", "00100", "00010", "00001", "10001", "01110"),
    "4": ("00010", "00110", "01010", "10010", "11111", "00010", "00010"),
    "5": ("11111", "10000", "11110", "00001", "00001", "10001", "01110"),
    "6": ("00110", "01000", "10000", "11110", "10001", "10001", "01110"),
    "7": ("11111", "00001", "00010", "00100", "01000", "01000", "01000"),
    "8": ("01110", "10001", "10001", "01110", "10001", "10001", "01110"),
    "9": ("01110", "10001", "10001", "01111", "00001", "00010", "01100"),
    ".": ("00000", "00000", "00000", "00000", "00000", "01100", "01100"),
    "-": ("00000", "00000", "00000", "11111", "00000", "00000", "00000"),
    ":": ("00000", "01100", "01100", "00000", "01100", "01100", "00000"),
    " ": ("00000",) * 7,
    "y": ("00000", "00000", "10001", "10001", "01111", "00001", "01110"),
    "e": ("00000", "00000", "01110", "10001", "11111", "10000", "01110"),
    "a": ("00000", "00000", "01110", "00001", "01111", "10001", "01111"),
    "r": ("00000", "00000", "10110", "11001", "10000", "10000", "10000"),
    "t": ("01000", "01000", "11100", "01000", "01000", "01001", "00110"),
    "f": ("00110", "01001", "01000", "11100", "01000", "01000", "01000"),
    "m": ("00000", "00000", "11010", "10101", "10101", "10001", "10001"),
    "s": ("00000", "00000", "01110", "10000", "01110", "00001", "11110"),
}
_BITMAPS = {c: np.array([[ch == "1" for ch in row] for row in rows], bool) for c, rows in _GLYPHS.items()}


def supported(text: str) -> bool:
    return all(c in _BITMAPS for c in text)


def label_mask(text: str, scale: int = 2) -> np.ndarray:
    """(7 * scale, len(text) * 6 * scale) bool: the pixels of ``text``, one blank column between glyphs."""
    if not text:
        return np.zeros((GLYPH_H * scale, 0), bool)
    cols = []
    for c in text:
        glyph = _BITMAPS.get(c, _BITMAPS[" "])
        cols.append(glyph)
        cols.append(np.zeros((GLYPH_H, 1), bool))
    mask = np.concatenate(cols[:-1], axis=1)
    return np.kron(mask, np.ones((scale, scale), bool)).astype(bool)


def label_box(text: str, scale: int, x: int = 0, y: int = 0) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the label's backing box, and where its glyphs start: ``x0 + pad``."""
    pad = 2 * scale
    mask = label_mask(text, scale)
    return x, y, x + mask.shape[1] + 2 * pad, y + mask.shape[0] + 2 * pad


def draw_label(image: np.ndarray, text: str, x: int, y: int, scale: int = 2,
               fg=(255, 255, 255), bg=(20, 20, 20)) -> None:
    """Draw ``text`` into ``image`` ((h, w, 3) uint8, top row first) on a dark box at (x, y)."""
    pad = 2 * scale
    mask = label_mask(text, scale)
    x0, y0, x1, y1 = label_box(text, scale, x, y)
    h, w = image.shape[:2]
    x1c, y1c = min(x1, w), min(y1, h)
    if x0 >= x1c or y0 >= y1c:
        return
    image[y0:y1c, x0:x1c] = bg
    gy, gx = y0 + pad, x0 + pad
    region = image[gy:gy + mask.shape[0], gx:gx + mask.shape[1]]
    region[mask[:region.shape[0], :region.shape[1]]] = fg
