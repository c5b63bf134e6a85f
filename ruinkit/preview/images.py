"""Reading and writing pictures through OpenImageIO (PNG with metadata), and videos through imageio."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ruinkit.errors import RuinkitError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")
VIDEO_SUFFIXES = (".mp4", ".gif")
METADATA_KEY = "ruinkit:preview"  # a PNG text chunk holding JSON (years, time codes, tiles)


def read_image(path: str, max_size: int | None = None) -> np.ndarray:
    """(h, w, 3) uint8 pixels of an image file, top row first, optionally shrunk to ``max_size``."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise RuinkitError(f"cannot read image {path}: {buf.geterror()}")
    spec = buf.spec()
    if max_size and max(spec.width, spec.height) > max_size:
        scale = max_size / max(spec.width, spec.height)
        roi = oiio.ROI(0, max(1, int(spec.width * scale)), 0, max(1, int(spec.height * scale)), 0, 1, 0, spec.nchannels)
        buf = oiio.ImageBufAlgo.resize(buf, roi=roi)
    pixels = buf.get_pixels(oiio.UINT8)
    if pixels is None:
        raise RuinkitError(f"cannot read image {path}")
    pixels = np.asarray(pixels).reshape(buf.spec().height, buf.spec().width, -1)
    if pixels.shape[2] == 1:
        pixels = np.repeat(pixels, 3, axis=2)
    elif pixels.shape[2] == 2:
        pixels = np.repeat(pixels[:, :, :1], 3, axis=2)
    return np.ascontiguousarray(pixels[:, :, :3])


def write_image(path: Path, image: np.ndarray, metadata: dict | None = None) -> None:
    """Write (h, w, 3) uint8 pixels; ``metadata`` goes into the file as JSON text."""
    import OpenImageIO as oiio

    path = Path(path)
    h, w = image.shape[:2]
    spec = oiio.ImageSpec(w, h, image.shape[2], oiio.UINT8)
    spec.attribute("Software", "ruinkit")
    spec.attribute("png:compressionLevel", 3)  # 2-3x faster than the default, files ~10 % larger
    if metadata is not None:
        text = json.dumps(metadata, sort_keys=True)
        spec.attribute(METADATA_KEY, text)
        spec.attribute("ImageDescription", text)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise RuinkitError(f"cannot write {path}: {oiio.geterror()}")
    try:
        if not out.open(str(tmp), spec) or not out.write_image(np.ascontiguousarray(image)):
            raise RuinkitError(f"cannot write {path}: {out.geterror()}")
    finally:
        out.close()
    tmp.replace(path)


def read_metadata(path: str | Path) -> dict:
    """The ``ruinkit:preview`` JSON written by :func:`write_image` (empty when absent)."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    spec = buf.spec()
    text = spec.get_string_attribute(METADATA_KEY) or spec.get_string_attribute("ImageDescription")
    try:
        return json.loads(text) if text else {}
    except json.JSONDecodeError:
        return {}


def write_video(path: Path, frames, fps: float) -> int:
    """Write an iterable of (h, w, 3) uint8 frames as MP4 (H.264 through imageio-ffmpeg) or GIF."""
    import imageio.v2 as imageio

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    count = 0
    if path.suffix.lower() == ".gif":
        writer = imageio.get_writer(str(tmp), mode="I", duration=1.0 / fps, loop=0)
    else:
        writer = imageio.get_writer(str(tmp), fps=fps, codec="libx264", quality=8, macro_block_size=8,
                                    ffmpeg_log_level="error", pixelformat="yuv420p")
    try:
        for frame in frames:
            writer.append_data(frame)
            count += 1
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    writer.close()
    tmp.replace(path)
    return count
