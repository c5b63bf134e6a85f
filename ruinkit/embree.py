"""Embree 4's C API through ctypes, on the library that embreex ships.

embreex (our ray dependency) copies a mesh into Embree one coordinate at a time through an
untyped numpy index: about 1.3 µs a triangle, most of ivy's BVH time on the town. Embree
itself can share our float32 array and build on every core in a tenth of that. This module
asks the same library directly: a scene over shared vertex and index buffers, and rays cast
16 at a time (``rtcIntersect16`` / ``rtcOccluded16``; ctypes releases Python's lock during
each call, so threads cast side by side). The scene is built with Embree's robust flag, as
embreex builds its scenes: the answers (triangle, distance, normal) are the same bits as
embreex's, which ``tests/test_rays.py`` checks.

:func:`library` finds the shared library beside embreex (``embreex.libs`` on Linux wheels,
``.dylibs`` on macOS), or at ``RUINKIT_EMBREE_LIB``. It checks the version and casts one ray
through a known triangle before saying yes; where anything is off it answers ``None`` and
:mod:`ruinkit.rays` uses embreex's own classes (slower, same answers).
"""

from __future__ import annotations

import ctypes
import glob
import os

import numpy as np

__all__ = ["Scene", "library", "PACKET"]

#: rays per Embree call
PACKET = 16
#: float32 fields per packet slot of the ray-and-hit struct: RTCRay16 (12) + RTCHit16 (9 with
#: one instance level) and room for two more instance levels, in 64-byte rows
HIT_FIELDS = 24
RAY_FIELDS = 12  # RTCRay16
INVALID = 0xFFFFFFFF  # RTC_INVALID_GEOMETRY_ID

_TRIANGLE = 0  # RTC_GEOMETRY_TYPE_TRIANGLE
_INDEX, _VERTEX = 0, 1  # RTC_BUFFER_TYPE_*
_UINT3, _FLOAT3 = 0x5003, 0x9003  # RTC_FORMAT_*
_ROBUST = 1 << 2  # RTC_SCENE_FLAG_ROBUST: embreex's flag; same answers as embreex
_VERSION_MAJOR = 1  # RTC_DEVICE_PROPERTY_VERSION_MAJOR

# ray struct rows (each 16 lanes)
ORG, TNEAR, DIR, TIME, TFAR, MASK, ID, FLAGS = 0, 3, 4, 7, 8, 9, 10, 11
NG, U, V, PRIM, GEOM = 12, 15, 16, 17, 18

_state: dict = {}  # "lib": CDLL or None once looked for; "device": (pid, handle)


def _candidates() -> list[str]:
    env = os.environ.get("RUINKIT_EMBREE_LIB", "").strip()
    if env:
        return [env]
    try:
        import embreex
    except ImportError:  # pragma: no cover - depends on the install
        return []
    root = os.path.dirname(os.path.dirname(os.path.abspath(embreex.__file__)))
    here = os.path.dirname(os.path.abspath(embreex.__file__))
    found = []
    for pattern in (os.path.join(root, "embreex.libs", "libembree4*.so*"),
                    os.path.join(here, ".dylibs", "libembree4*.dylib"),
                    os.path.join(root, "embreex.libs", "embree4*.dll")):
        found += sorted(glob.glob(pattern))
    return found


def _bind(lib) -> None:
    v, u, i, s = ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_size_t
    sig = {
        "rtcNewDevice": (v, [ctypes.c_char_p]),
        "rtcGetDeviceProperty": (ctypes.c_ssize_t, [v, i]),
        "rtcGetDeviceError": (i, [v]),
        "rtcNewScene": (v, [v]),
        "rtcSetSceneFlags": (None, [v, i]),
        "rtcNewGeometry": (v, [v, i]),
        "rtcSetSharedGeometryBuffer": (None, [v, i, u, i, v, s, s, s]),
        "rtcCommitGeometry": (None, [v]),
        "rtcAttachGeometry": (u, [v, v]),
        "rtcReleaseGeometry": (None, [v]),
        "rtcCommitScene": (None, [v]),
        "rtcReleaseScene": (None, [v]),
        "rtcIntersect16": (None, [v, v, v, v]),
        "rtcOccluded16": (None, [v, v, v, v]),
    }
    for name, (res, args) in sig.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args


def _device(lib) -> int:
    """One Embree device per process (a forked child makes its own)."""
    pid, handle = _state.get("device", (None, None))
    if pid != os.getpid():
        handle = lib.rtcNewDevice(None)
        if not handle:
            raise RuntimeError("Embree could not create a device")
        _state["device"] = (os.getpid(), handle)
    return handle


def _works(lib) -> bool:
    """Embree 4, and a ray down through a known triangle comes back as our struct layout says."""
    if lib.rtcGetDeviceProperty(_device(lib), _VERSION_MAJOR) != 4:
        return False
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32)
    scene = Scene(tri, lib)
    origins = np.array([[0.25, 0.25, 2.0], [5.0, 5.0, 2.0]])
    prim, t, ng = scene.intersect(origins, np.array([[0, 0, -1.0]] * 2), np.array([10.0, 10.0]))
    hit = scene.occluded(origins, np.array([[0, 0, -1.0]] * 2), np.array([10.0, 10.0]))
    return (prim.tolist() == [0, -1] and abs(t[0] - 2.0) < 1e-6 and ng[0, 2] > 0
            and hit.tolist() == [True, False])


def library():
    """The Embree 4 library as a bound ``ctypes.CDLL``, or ``None`` where it cannot be used."""
    if "lib" in _state:
        return _state["lib"]
    _state["lib"] = None
    for path in _candidates():
        try:
            lib = ctypes.CDLL(path)
            _bind(lib)
            if _works(lib):
                _state["lib"] = lib
                break
        except (OSError, AttributeError, RuntimeError):
            continue
    return _state["lib"]


def _packets(n: int, fields: int) -> np.ndarray:
    """An uninitialised (packets, fields, 16) float32 array, 64-byte aligned as Embree needs."""
    count = -(-n // PACKET)
    raw = np.empty(count * fields * PACKET + PACKET, np.float32)
    skip = (-raw.ctypes.data % 64) // 4
    return raw[skip:skip + count * fields * PACKET].reshape(count, fields, PACKET)


def _lanes(values: np.ndarray, count: int) -> np.ndarray:
    """(n, 3) -> (count, 3, 16), padded with zeros."""
    pad = np.zeros((count * PACKET, 3), np.float32)
    pad[:len(values)] = values
    return pad.reshape(count, PACKET, 3).transpose(0, 2, 1)


class Scene:
    """A committed Embree scene over (t, 3, 3) float32 triangles; primitive ids are row numbers.

    The vertex array is shared with Embree (not copied), so the scene keeps it alive.
    """

    def __init__(self, triangles: np.ndarray, lib=None):
        self._lib = lib if lib is not None else library()
        # our own copy: Embree reads it for the scene's life, and a caller may reuse its array
        tris = np.array(triangles, np.float32, order="C", copy=True).reshape(-1, 3, 3)
        self.count = len(tris)
        self._vertices = tris.reshape(-1, 3)
        self._indices = np.arange(3 * self.count, dtype=np.uint32).reshape(-1, 3)
        lib = self._lib
        device = _device(lib)
        self._handle = lib.rtcNewScene(device)
        lib.rtcSetSceneFlags(self._handle, _ROBUST)
        if self.count:
            geom = lib.rtcNewGeometry(device, _TRIANGLE)
            lib.rtcSetSharedGeometryBuffer(geom, _VERTEX, 0, _FLOAT3, self._vertices.ctypes.data, 0, 12,
                                           len(self._vertices))
            lib.rtcSetSharedGeometryBuffer(geom, _INDEX, 0, _UINT3, self._indices.ctypes.data, 0, 12, self.count)
            lib.rtcCommitGeometry(geom)
            lib.rtcAttachGeometry(self._handle, geom)
            lib.rtcReleaseGeometry(geom)
        lib.rtcCommitScene(self._handle)
        error = lib.rtcGetDeviceError(device)
        if error:
            raise RuntimeError(f"Embree could not build a scene of {self.count} triangles (error {error})")

    def __del__(self):
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._lib.rtcReleaseScene(handle)

    def pack(self, origins, dirs, tmax, fields: int) -> np.ndarray:
        """Rays as Embree's 16-wide struct: tnear 0, full mask, no hit yet."""
        count = -(-len(origins) // PACKET)
        buf = _packets(len(origins), fields)
        bits = buf.view(np.uint32)
        buf[:, ORG:ORG + 3] = _lanes(origins, count)
        buf[:, DIR:DIR + 3] = _lanes(dirs, count)
        far = np.zeros(count * PACKET, np.float32)
        far[:len(tmax)] = tmax
        buf[:, TFAR] = far.reshape(count, PACKET)
        buf[:, TNEAR] = buf[:, TIME] = 0.0
        bits[:, MASK] = INVALID
        bits[:, ID] = bits[:, FLAGS] = 0
        if fields > RAY_FIELDS:
            buf[:, NG:PRIM] = 0.0
            bits[:, PRIM:] = INVALID
        return buf

    def cast(self, buf: np.ndarray, n: int, first: int, last: int, occluded: bool) -> None:
        """Cast packets ``first:last`` of ``buf`` (holding ``n`` rays) in place."""
        if not len(buf) or first >= last:
            return
        fn = self._lib.rtcOccluded16 if occluded else self._lib.rtcIntersect16
        full = np.full(PACKET, -1, np.int32)
        tail = np.where(np.arange(PACKET) < n - PACKET * (len(buf) - 1), -1, 0).astype(np.int32)
        base, stride, handle = buf.ctypes.data, buf.strides[0], self._handle
        valid = full.ctypes.data
        end = min(last, len(buf) - 1)
        for p in range(first, end):
            fn(valid, handle, base + p * stride, None)
        if last == len(buf):
            fn(tail.ctypes.data, handle, base + (len(buf) - 1) * stride, None)

    @staticmethod
    def begin_later_cast(buf: np.ndarray) -> tuple:
        """Ready an intersect buffer already cast on one scene for a cast on another that may
        only replace a hit by a strictly nearer one: Embree keeps a hit at ``t <= tfar``, so a
        ray that has a hit ends one float before it. Returns what :meth:`end_later_cast` needs."""
        bits = buf.view(np.uint32)
        had = bits[:, PRIM] != INVALID
        kept = (buf[:, TFAR].copy(), buf[:, NG:NG + 3].copy(), bits[:, PRIM].copy())
        buf[:, TFAR] = np.where(had, np.nextafter(buf[:, TFAR], np.float32(-np.inf)), buf[:, TFAR])
        bits[:, PRIM] = INVALID
        return kept

    @staticmethod
    def end_later_cast(buf: np.ndarray, kept) -> np.ndarray:
        """(packets, 16) bool: the rays the last cast gave a new hit; the others get their hit
        (and end) back."""
        bits = buf.view(np.uint32)
        new = bits[:, PRIM] != INVALID
        if kept is None:
            return new
        tfar, ng, prim = kept
        old = ~new
        buf[:, TFAR] = np.where(old, tfar, buf[:, TFAR])
        buf[:, NG:NG + 3] = np.where(old[:, None, :], ng, buf[:, NG:NG + 3])
        bits[:, PRIM] = np.where(old, prim, bits[:, PRIM])
        return new

    @staticmethod
    def hits(buf: np.ndarray, n: int):
        """(triangle or -1, distance or inf, geometric normal) of an intersect buffer."""
        prim = buf.view(np.uint32)[:, PRIM].reshape(-1)[:n].astype(np.int64)
        hit = prim != INVALID
        prim[~hit] = -1
        t = np.where(hit, buf[:, TFAR].reshape(-1)[:n].astype(np.float64), np.inf)
        ng = buf[:, NG:NG + 3].transpose(0, 2, 1).reshape(-1, 3)[:n]
        return prim, t, np.where(hit[:, None], ng, np.float32(0))

    @staticmethod
    def blocked(buf: np.ndarray, n: int) -> np.ndarray:
        """(n,) bool of an occluded buffer: Embree sets tfar to -inf on a hit."""
        return np.isneginf(buf[:, TFAR].reshape(-1)[:n])

    def intersect(self, origins, dirs, tmax):
        """One thread; :class:`ruinkit.rays.Triangles` spreads large batches over threads."""
        n = len(origins)
        buf = self.pack(np.asarray(origins, np.float32), np.asarray(dirs, np.float32),
                        np.asarray(tmax, np.float32), HIT_FIELDS)
        self.cast(buf, n, 0, len(buf), occluded=False)
        return self.hits(buf, n)

    def occluded(self, origins, dirs, tmax):
        n = len(origins)
        buf = self.pack(np.asarray(origins, np.float32), np.asarray(dirs, np.float32),
                        np.asarray(tmax, np.float32), RAY_FIELDS)
        self.cast(buf, n, 0, len(buf), occluded=True)
        return self.blocked(buf, n)
