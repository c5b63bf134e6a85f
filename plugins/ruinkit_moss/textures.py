"""Moss textures with OpenImageIO: a tileable moss tile, coverage rasterised into UV space,
and moss-blended copies of the base textures (``c = c_tex + (c_moss - c_tex) * f``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

try:
    import OpenImageIO as oiio
except ImportError:  # pragma: no cover - depends on the install
    oiio = None


def have_oiio() -> bool:
    return oiio is not None


def read_image(path: str | Path) -> np.ndarray | None:
    """(h, w, c) float32 in [0, 1], or None when the file is missing or unreadable."""
    if oiio is None or not path or not Path(path).is_file():
        return None
    buf = oiio.ImageBuf(str(path))
    if buf.has_error or buf.spec().width <= 0:
        return None
    pixels = buf.get_pixels(oiio.FLOAT)
    if buf.has_error or pixels is None or pixels.size == 0:
        return None
    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    return pixels


def write_image(path: str | Path, pixels: np.ndarray) -> None:
    """Write (h, w, c) float in [0, 1] as 8-bit (PNG by extension), creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = np.ascontiguousarray(np.clip(np.rint(np.asarray(pixels) * 255.0), 0, 255).astype(np.uint8))
    h, w, c = data.shape
    buf = oiio.ImageBuf(oiio.ImageSpec(w, h, c, oiio.UINT8))
    buf.set_pixels(oiio.ROI(0, w, 0, h, 0, 1, 0, c), data)
    tmp = path.with_name(path.name + ".tmp" + path.suffix)
    if not buf.write(str(tmp)):
        raise OSError(f"could not write {path}: {buf.geterror()}")
    tmp.replace(path)


def moss_tile(size: int, color, rng: np.random.Generator) -> np.ndarray:
    """A tileable moss texture (size, size, 3) float in [0, 1] around ``color``.

    Band-limited noise built from integer-frequency Fourier modes is periodic by
    construction, so the tile repeats without seams.
    """
    size = int(max(8, size))
    spectrum = rng.normal(size=(size, size)) + 1j * rng.normal(size=(size, size))
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.fftfreq(size)[None, :] * size
    f = np.sqrt(fx * fx + fy * fy)
    amp = np.where(f > 0, 1.0 / np.maximum(f, 1.0) ** 1.6, 0.0)
    noise = np.real(np.fft.ifft2(spectrum * amp))
    noise = (noise - noise.mean()) / (noise.std() + 1e-12)
    fine = np.real(np.fft.ifft2((rng.normal(size=(size, size)) + 0j) * (f > size / 6)))
    fine = (fine - fine.mean()) / (fine.std() + 1e-12)
    base = np.asarray(color, dtype=np.float64).reshape(1, 1, 3)
    light = 1.0 + 0.35 * np.tanh(0.8 * noise)[..., None] + 0.08 * fine[..., None]
    tint = np.stack([0.9 + 0.1 * np.tanh(noise), 1.0 + 0.12 * np.tanh(noise), 0.8 + 0.1 * np.tanh(-noise)],
                    axis=-1)
    return np.clip(base * light * tint, 0.0, 1.0).astype(np.float32)


def tile_to(tile: np.ndarray, height: int, width: int, repeats: float) -> np.ndarray:
    """Sample a tileable (s, s, c) image over a (height, width) grid, ``repeats`` times
    across the unit UV square (nearest texel, wrapping)."""
    s_h, s_w = tile.shape[:2]
    ys = (np.floor((np.arange(height) + 0.5) / height * repeats * s_h).astype(np.int64)) % s_h
    xs = (np.floor((np.arange(width) + 0.5) / width * repeats * s_w).astype(np.int64)) % s_w
    return tile[ys[:, None], xs[None, :]]


def rasterise(uv: np.ndarray, values: np.ndarray, width: int, height: int,
              chunk_pixels: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """Splat per-corner values of UV triangles into a (height, width) grid.

    uv : (t, 3, 2) float texture coordinates (v up, wrapped into [0, 1))
    values : (t, 3) float, interpolated barycentrically
    Returns (sum (h, w) float64, count (h, w) float64). Triangles too small to cover a pixel
    centre add their centroid value to the pixel under it, so none is lost.
    """
    total = np.zeros(height * width)
    count = np.zeros(height * width)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 3, 2)
    values = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(uv).all(axis=(1, 2)) & np.isfinite(values).all(axis=1)
    uv, values = uv[ok], values[ok]
    if not len(uv):
        return total.reshape(height, width), count.reshape(height, width)
    uv = uv - np.floor(uv.min(axis=1, keepdims=True))  # move each triangle into [0, 1)+
    px = np.stack([uv[..., 0] * width, (1.0 - uv[..., 1]) * height], axis=-1)  # row 0 at the top
    lo = np.floor(px.min(axis=1) - 0.5).astype(np.int64) + 1
    hi = np.floor(px.max(axis=1) - 0.5).astype(np.int64)
    nx = np.clip(hi[:, 0] - lo[:, 0] + 1, 0, width)
    ny = np.clip(hi[:, 1] - lo[:, 1] + 1, 0, height)
    npx = nx * ny
    # centroid splat (covers sliver and sub-pixel triangles)
    c = px.mean(axis=1)
    cx = np.floor(c[:, 0]).astype(np.int64) % width
    cy = np.floor(c[:, 1]).astype(np.int64) % height
    flat = cy * width + cx
    total += np.bincount(flat, weights=values.mean(axis=1), minlength=height * width)
    count += np.bincount(flat, minlength=height * width)
    order = np.nonzero(npx > 0)[0]
    if not len(order):
        return total.reshape(height, width), count.reshape(height, width)
    bounds = np.cumsum(npx[order])
    start = 0
    while start < len(order):
        stop = int(np.searchsorted(bounds, (bounds[start - 1] if start else 0) + chunk_pixels, side="right"))
        stop = max(stop, start + 1)
        sel = order[start:stop]
        start = stop
        reps = npx[sel]
        tri = np.repeat(np.arange(len(sel)), reps)
        k = np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps)
        ix = lo[sel, 0][tri] + k % nx[sel][tri]
        iy = lo[sel, 1][tri] + k // nx[sel][tri]
        p = np.stack([ix + 0.5, iy + 0.5], axis=1)
        a, b, cc = px[sel, 0][tri], px[sel, 1][tri], px[sel, 2][tri]
        v0, v1, v2 = b - a, cc - a, p - a
        d00 = (v0 * v0).sum(1)
        d01 = (v0 * v1).sum(1)
        d11 = (v1 * v1).sum(1)
        d20 = (v2 * v0).sum(1)
        d21 = (v2 * v1).sum(1)
        den = d00 * d11 - d01 * d01
        good = np.abs(den) > 1e-18
        den = np.where(good, den, 1.0)
        w1 = (d11 * d20 - d01 * d21) / den
        w2 = (d00 * d21 - d01 * d20) / den
        w0 = 1.0 - w1 - w2
        inside = good & (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        vals = values[sel][tri]
        val = w0 * vals[:, 0] + w1 * vals[:, 1] + w2 * vals[:, 2]
        flat = (iy % height) * width + (ix % width)
        total += np.bincount(flat[inside], weights=val[inside], minlength=height * width)
        count += np.bincount(flat[inside], minlength=height * width)
    return total.reshape(height, width), count.reshape(height, width)


def coverage_map(total: np.ndarray, count: np.ndarray, dilate: int = 2) -> np.ndarray:
    """Mean coverage per texel (h, w) in [0, 1], grown ``dilate`` texels into empty ones so
    filtering at UV-island borders does not pull in uncovered texels."""
    cov = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
    have = count > 0
    for _ in range(int(dilate)):
        acc = np.zeros_like(cov)
        num = np.zeros_like(cov)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            acc += np.roll(np.where(have, cov, 0.0), (dy, dx), axis=(0, 1))
            num += np.roll(have, (dy, dx), axis=(0, 1))
        grow = ~have & (num > 0)
        cov[grow] = acc[grow] / num[grow]
        have = have | grow
    return np.clip(cov, 0.0, 1.0)


def blend(texture: np.ndarray, moss: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """``c = c_tex + (c_moss - c_tex) * f`` on the colour channels; alpha kept.

    texture : (h, w, c) float; moss : (h, w, 3) float; coverage : (h, w) float in [0, 1]
    """
    out = np.array(texture, dtype=np.float32, copy=True)
    ch = min(3, out.shape[2])
    m = moss[..., :ch] if moss.shape[2] >= ch else np.repeat(moss[..., :1], ch, axis=2)
    f = coverage[..., None].astype(np.float32)
    out[..., :ch] = out[..., :ch] + (m - out[..., :ch]) * f
    return out


def sample_nearest(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Colours (n, 3) of ``image`` at texture coordinates uv (n, 2), wrapping."""
    h, w = image.shape[:2]
    x = (np.floor(np.mod(uv[:, 0], 1.0) * w).astype(np.int64)) % w
    y = (np.floor((1.0 - np.mod(uv[:, 1], 1.0)) * h).astype(np.int64)) % h
    c = image[y, x]
    if c.shape[1] >= 3:
        return c[:, :3]
    return np.repeat(c[:, :1], 3, axis=1)
