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
              chunk_pixels: int = 1 << 19) -> tuple[np.ndarray, np.ndarray]:
    """Splat per-corner values of UV triangles into a (height, width) grid, wrapping.

    uv : (t, 3, 2) float texture coordinates (v up; any range, the texture repeats)
    values : (t, 3) or (t, 3, k) float, interpolated barycentrically
    Returns (sum (h, w, k) float64, count (h, w) float64). Triangles too small to cover a
    pixel centre add their centroid value to the pixel under it, so none is lost; triangles
    that cover the whole tile once or more (tiled UVs) add their mean value evenly, weighted
    by how many times they cover it, which keeps the work bounded.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 3, 2)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 2:
        values = values[:, :, None]
    k_ch = values.shape[2]
    size = height * width
    total = np.zeros((size, k_ch))
    count = np.zeros(size)
    ok = np.isfinite(uv).all(axis=(1, 2)) & np.isfinite(values).all(axis=(1, 2))
    uv, values = uv[ok], values[ok]

    def add(flat, vals, weights=None):
        count[:] += np.bincount(flat, weights=weights, minlength=size)
        for c in range(k_ch):
            w = vals[:, c] if weights is None else vals[:, c] * weights
            total[:, c] += np.bincount(flat, weights=w, minlength=size)

    if not len(uv):
        return total.reshape(height, width, k_ch), count.reshape(height, width)
    uv = uv - np.floor(uv.min(axis=1, keepdims=True))  # move each triangle into [0, 1)+
    px = np.stack([uv[..., 0] * width, (1.0 - uv[..., 1]) * height], axis=-1)  # row 0 at the top
    px[..., 1] += np.ceil(-px[..., 1].min(axis=1, keepdims=True) / height) * height
    lo = np.floor(px.min(axis=1) - 0.5).astype(np.int64) + 1
    hi = np.floor(px.max(axis=1) - 0.5).astype(np.int64)
    nx = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    ny = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    npx = nx * ny
    e1, e2 = px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    big = area >= size
    if big.any():  # tiled: spread evenly
        times = area[big] / size
        mean = values[big].mean(axis=1)
        count[:] += times.sum()
        total[:] += (mean * times[:, None]).sum(axis=0)[None, :]
    small = ~big
    # centroid splat (covers sliver and sub-pixel triangles)
    c = px[small].mean(axis=1)
    flat = (np.floor(c[:, 1]).astype(np.int64) % height) * width + np.floor(c[:, 0]).astype(np.int64) % width
    add(flat, values[small].mean(axis=1))
    order = np.nonzero(small & (npx > 0))[0]
    if not len(order):
        return total.reshape(height, width, k_ch), count.reshape(height, width)
    # per triangle: the inverse of its edge matrix, so a texel's barycentrics cost 4 products
    a_pt = px[:, 0]
    v0, v1 = px[:, 1] - a_pt, px[:, 2] - a_pt
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    good_tri = np.abs(den) > 1e-12
    den = np.where(good_tri, den, 1.0)
    inv = np.stack([v1[:, 1] / den, -v1[:, 0] / den, -v0[:, 1] / den, v0[:, 0] / den], axis=1)
    order = order[good_tri[order]]
    bounds = np.cumsum(npx[order])
    start = 0
    while start < len(order):
        stop = int(np.searchsorted(bounds, (bounds[start - 1] if start else 0) + chunk_pixels, side="right"))
        stop = max(stop, start + 1)
        sel = order[start:stop]
        start = stop
        reps = npx[sel]
        tri = np.repeat(sel, reps)
        k = np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps)
        nxt = nx[tri]
        ix = lo[tri, 0] + k % nxt
        iy = lo[tri, 1] + k // nxt
        dx = ix + 0.5 - a_pt[tri, 0]
        dy = iy + 0.5 - a_pt[tri, 1]
        m = inv[tri]
        w1 = m[:, 0] * dx + m[:, 1] * dy
        w2 = m[:, 2] * dx + m[:, 3] * dy
        inside = (w1 >= -1e-9) & (w2 >= -1e-9) & (w1 + w2 <= 1 + 1e-9)
        tri, w1, w2 = tri[inside], w1[inside][:, None], w2[inside][:, None]
        vals = values[tri]
        val = vals[:, 0] + w1 * (vals[:, 1] - vals[:, 0]) + w2 * (vals[:, 2] - vals[:, 0])
        flat = (iy[inside] % height) * width + (ix[inside] % width)
        add(flat, val)
    return total.reshape(height, width, k_ch), count.reshape(height, width)


def upsample(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear, wrapping resize of a (h, w) map to (height, width)."""
    h, w = image.shape
    if (h, w) == (height, width):
        return image
    ys = (np.arange(height) + 0.5) * h / height - 0.5
    xs = (np.arange(width) + 0.5) * w / width - 0.5
    y0, x0 = np.floor(ys).astype(np.int64), np.floor(xs).astype(np.int64)
    fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
    y0, y1 = y0 % h, (y0 + 1) % h
    x0, x1 = x0 % w, (x0 + 1) % w
    top = image[y0][:, x0] * (1 - fx) + image[y0][:, x1] * fx
    bot = image[y1][:, x0] * (1 - fx) + image[y1][:, x1] * fx
    return top * (1 - fy) + bot * fy


def coverage_map(total: np.ndarray, count: np.ndarray, dilate: int = 2) -> np.ndarray:
    """Mean coverage per texel, (h, w, k) in [0, 1], grown ``dilate`` texels into empty ones
    so filtering at UV-island borders does not pull in uncovered texels.

    total : (h, w, k) float, count : (h, w) float (from :func:`rasterise`)
    """
    have = count > 0
    cov = np.where(have[..., None], total / np.maximum(count, 1e-12)[..., None], 0.0)
    for _ in range(int(dilate)):
        acc = np.zeros_like(cov)
        num = np.zeros(count.shape)
        for shift in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            acc += np.roll(np.where(have[..., None], cov, 0.0), shift, axis=(0, 1))
            num += np.roll(have, shift, axis=(0, 1))
        grow = ~have & (num > 0)
        cov[grow] = acc[grow] / num[grow][:, None]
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
