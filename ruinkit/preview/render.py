"""Headless preview renders of the composed ruin with OpenGL (moderngl on EGL).

On a machine with no display and no GPU, EGL with Mesa's llvmpipe renders on the CPU
(Debian packages libegl1 and libgl1-mesa-dri; ``make system-deps`` installs them).

One frame: read the stage at the time code (:mod:`ruinkit.preview.scene_data`), build a
triangle soup per texture (ivy stems become camera-facing ribbons at least a pixel wide),
draw a shadow map from the scene's DistantLight (or a default sun) and a depth map from the
camera, then the lit pass with multisampling, and read the pixels back. The lit pass darkens
its ambient light by a soft screen-space ambient occlusion read from the camera's depth map
(crevices, the foot of walls, window reveals). Colours are linear in the shader and written
as sRGB.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from ruinkit.errors import RuinkitError
from ruinkit.preview.scene_data import SceneData

FOVY_DEG = 35.0
SKY = (0.74, 0.80, 0.86)


# --------------------------------------------------------------------------------------------
# matrices (column-vector convention; uploaded transposed)


def perspective(fovy: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(fovy / 2.0)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def orthographic(l, r, b, t, n, f) -> np.ndarray:
    m = np.eye(4)
    m[0, 0], m[1, 1], m[2, 2] = 2 / (r - l), 2 / (t - b), -2 / (f - n)
    m[0, 3], m[1, 3], m[2, 3] = -(r + l) / (r - l), -(t + b) / (t - b), -(f + n) / (f - n)
    return m


def look_at(eye, target, up) -> np.ndarray:
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    if np.linalg.norm(s) < 1e-9:
        s = np.cross(f, np.roll(up, 1))
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


@dataclass
class View:
    """A perspective camera: column-vector view matrix (4, 4), vertical field of view (radians)."""

    view: np.ndarray
    fovy: float
    near: float
    far: float

    @property
    def eye(self) -> np.ndarray:
        return np.linalg.inv(self.view)[:3, 3]

    def projection(self, aspect: float) -> np.ndarray:
        return perspective(self.fovy, aspect, self.near, self.far)


def up_vector(up_axis: str) -> np.ndarray:
    return np.array([0.0, 1.0, 0.0]) if up_axis == "Y" else np.array([0.0, 0.0, 1.0])


def auto_view(lo: np.ndarray, hi: np.ndarray, up_axis: str, aspect: float, fovy_deg: float = FOVY_DEG,
              points: np.ndarray | None = None) -> View:
    """Frame the scene from a 3/4 view above: every point (or, without ``points``, every corner
    of the box (lo, hi)) inside the picture, centred on the picture."""
    up = up_vector(up_axis)
    direction = np.array([1.0, 0.75, 1.0]) if up_axis == "Y" else np.array([1.0, -1.0, 0.75])
    direction /= np.linalg.norm(direction)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if points is None or not len(points):
        points = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    f = -direction
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    fovy = math.radians(fovy_deg)
    ty = math.tan(fovy / 2)
    tx = ty * aspect
    center = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    for _ in range(3):  # fit the distance, then move the centre to the middle of what is seen
        rel = points - center
        depth_off = rel @ f
        dist = float(np.max(np.maximum(np.abs(rel @ s) / tx, np.abs(rel @ u) / ty) - depth_off))
        dist = max(dist * 1.04, radius * 0.3, 1e-2)
        depth = dist + depth_off
        x = (rel @ s) / (depth * tx)
        y = (rel @ u) / (depth * ty)
        shift_x = (x.max() + x.min()) / 2 * dist * tx
        shift_y = (y.max() + y.min()) / 2 * dist * ty
        center = center + s * shift_x + u * shift_y
    rel = points - center
    dist = float(np.max(np.maximum(np.abs(rel @ s) / tx, np.abs(rel @ u) / ty) - rel @ f))
    dist = max(dist * 1.04, radius * 0.3, 1e-2)
    eye = center - f * dist
    near = max(dist - 2 * radius, dist * 1e-3)
    return View(look_at(eye, center, up), fovy, near, dist + 2 * radius)


def camera_view(world: np.ndarray, h_aperture: float, v_aperture: float, focal: float, clip, aspect: float) -> View:
    """A UsdGeom.Camera (row-vector world matrix) fitted horizontally to the image, as USD does."""
    cam_to_world = world.T
    fovx = 2 * math.atan(h_aperture / (2 * focal))
    fovy = 2 * math.atan(math.tan(fovx / 2) / aspect)
    return View(np.linalg.inv(cam_to_world), fovy, max(float(clip[0]), 1e-4), float(clip[1]))


# --------------------------------------------------------------------------------------------
# geometry to vertex arrays


def _flat_normals(corners: np.ndarray) -> np.ndarray:
    tri = corners.reshape(-1, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1), 0.0)
    return np.repeat(n, 3, axis=0).astype(np.float32)


FLOATS = 15  # pos 3, normal 3, colour 3, uv 2, moss colour 3 + coverage 1
SEGMENT_FLOATS = 14  # p0 3, p1 3, widths 2, colour0 3, colour1 3
_QUAD = np.array([[0, -1], [0, 1], [1, 1], [0, -1], [1, 1], [1, -1]], np.float32)  # (t, side)


def piece_vertices(m) -> tuple[str | None, np.ndarray]:
    """(texture or None, (t * 3, 15) float32 interleaved corners) of one MeshPiece."""
    corners = m.corners
    n = len(corners)
    textured = bool(m.texture and m.corner_uvs is not None)
    uv = m.corner_uvs.reshape(-1, 2) if textured else np.zeros((n, 2), np.float32)
    moss = np.zeros((n, 4), np.float32)
    if m.corner_moss is not None:
        moss[:, :3] = m.moss_color
        moss[:, 3] = m.corner_moss.reshape(-1)
    arr = np.concatenate([corners, _flat_normals(corners), m.corner_colors.reshape(-1, 3), uv, moss], axis=1)
    arr = arr.astype(np.float32).reshape(-1, 3, FLOATS)
    arr = arr[np.isfinite(arr).all(axis=(1, 2))]
    return (m.texture if textured else None), np.ascontiguousarray(arr.reshape(-1, FLOATS))


def _corners(pieces) -> np.ndarray:
    """(t * 3, 3) float32 triangle corners of many pieces, gathered in one go (pieces of one
    prim share their points array; each array is taken once)."""
    first: dict[int, int] = {}  # id(points) -> its row in the stacked points
    chunks, offsets, rows = [], [], 0
    for m in pieces:
        row = first.get(id(m.points))
        if row is None:
            row = first[id(m.points)] = rows
            chunks.append(m.points)
            rows += len(m.points)
        offsets.append(row)
    offsets = np.repeat(np.array(offsets, np.int64), [len(m.triangles) for m in pieces])
    triangles = np.concatenate([m.triangles for m in pieces]) + offsets[:, None]
    return np.concatenate(chunks)[triangles].reshape(-1, 3).astype(np.float32)


def batches(data: SceneData) -> dict:
    """The non-instanced meshes as interleaved vertex arrays (n, 15) float32 [pos, normal,
    colour, uv, moss rgba], keyed by texture path (or None). Pieces are gathered per texture
    and converted in one go (thousands of fragments, few numpy calls each)."""
    groups: dict = {}
    for m in data.meshes:
        if len(m.triangles):
            textured = bool(m.texture and m.corner_uvs is not None)
            groups.setdefault(m.texture if textured else None, []).append(m)
    out = {}
    for key, pieces in groups.items():
        corners = _corners(pieces)
        n = len(corners)
        arr = np.zeros((n, FLOATS), np.float32)
        arr[:, 0:3] = corners
        arr[:, 3:6] = _flat_normals(corners)
        arr[:, 6:9] = np.concatenate([m.corner_colors.reshape(-1, 3) for m in pieces])
        if key is not None:
            arr[:, 9:11] = np.concatenate([m.corner_uvs.reshape(-1, 2) for m in pieces])
        mossy = [m.corner_moss is not None for m in pieces]
        if any(mossy):
            corners_of = np.array([len(m.triangles) * 3 for m in pieces])
            none = np.zeros(3, np.float32)
            arr[:, 11:14] = np.repeat(np.array([m.moss_color if has else none for m, has in zip(pieces, mossy)],
                                               np.float32), corners_of, axis=0)
            zeros = np.zeros(int(corners_of.max()), np.float32)
            arr[:, 14] = np.concatenate([m.corner_moss.reshape(-1) if has else zeros[:k]
                                         for m, has, k in zip(pieces, mossy, corners_of.tolist())])
        arr = arr.reshape(-1, 3, FLOATS)
        finite = np.isfinite(arr).all(axis=(1, 2))
        out[key] = np.ascontiguousarray(arr if finite.all() else arr[finite]).reshape(-1, FLOATS)
    return out


LOD_MIN_INSTANCES = 256  # sets smaller than this are always drawn in full
LOD_MAX_THINNING = 16


def thin_instances(mats: np.ndarray, radius: float, eye: np.ndarray, px_per_unit: float) -> np.ndarray:
    """Stochastic level of detail for huge sets of sub-pixel instances (ivy leaves seen from afar).

    When the median instance spans under a pixel, keep every k-th instance (k ~ 1 / size²,
    at most 16) and grow each kept one by sqrt(k) about its origin, so the covered area (the
    green of a leafy wall) stays the same while k times fewer triangles are drawn.
    mats : (n, 4, 4) row-vector world matrices. Returns the matrices to draw.
    """
    k = _thinning(mats, radius, eye, px_per_unit)
    if k <= 1:
        return mats
    kept = mats[::k].copy()
    kept[:, :3, :3] *= np.sqrt(k)
    return kept


def _thinning(mats: np.ndarray, radius: float, eye: np.ndarray, px_per_unit: float) -> int:
    """k of :func:`thin_instances` (1: draw them all)."""
    if len(mats) < LOD_MIN_INSTANCES or radius <= 0:
        return 1
    scale = np.cbrt(np.abs(np.linalg.det(mats[:, :3, :3])))
    dist = np.linalg.norm(mats[:, 3, :3] - eye, axis=1)
    px = 2 * radius * scale * px_per_unit / np.maximum(dist, 1e-9)
    size = float(np.median(px))
    if size >= 1.0 or size <= 0:
        return 1
    return int(min(LOD_MAX_THINNING, max(1, np.floor(1.0 / (size * size)))))


def instance_batches(data: SceneData, eye: np.ndarray | None = None, px_per_unit: float | None = None,
                     lod: bool = True) -> list[tuple[str | None, np.ndarray, np.ndarray]]:
    """(texture, prototype vertices (n, 15), instances (k, 20) float32) per InstanceSet: each
    instance's matrix (16; a matrix row-major as USD writes it is the column-major GL matrix of
    the same transform) and its colour (rgb and a weight: 1 replaces the prototype's colour,
    0 keeps it). With ``lod``, huge sets of sub-pixel instances are thinned
    (:func:`thin_instances`)."""
    out = []
    for inst in data.instances:
        if not len(inst.matrices) or not len(inst.piece.triangles):
            continue
        key, arr = piece_vertices(inst.piece)
        mats = inst.matrices
        colors = np.zeros((len(mats), 4), np.float32)
        if inst.colors is not None:
            colors[:, :3] = inst.colors
            colors[:, 3] = 1.0
        if lod and eye is not None and px_per_unit:
            used = inst.piece.points[np.unique(inst.piece.triangles)]
            radius = float(np.linalg.norm(used, axis=1).max()) if len(used) else 0.0
            k = _thinning(mats, radius, eye, px_per_unit)
            if k > 1:
                mats, colors = thin_instances(mats, radius, eye, px_per_unit), colors[::k]
        rows = np.concatenate([mats.reshape(-1, 16), colors], axis=1).astype(np.float32)
        rows = rows[np.isfinite(rows).all(axis=1)]
        if len(arr) and len(rows):
            out.append((key, arr, np.ascontiguousarray(rows)))
    return out


def segments(data: SceneData) -> np.ndarray:
    """Every curve segment as one ribbon instance: (k, 14) float32 [p0, p1, w0, w1, c0, c1].

    Segments of zero length (points not grown yet sit at the tip) or zero width (withered)
    are left out."""
    out = []
    for c in data.curves:
        if len(c.points) < 2:
            continue
        valid = np.ones(len(c.points), bool)
        valid[np.cumsum(c.counts) - 1] = False  # the last point of a curve starts no segment
        i0 = np.nonzero(valid)[0]
        i0 = i0[i0 + 1 < len(c.points)]
        p0, p1 = c.points[i0], c.points[i0 + 1]
        w0, w1 = c.widths[i0], c.widths[i0 + 1]
        ok = (np.linalg.norm(p1 - p0, axis=1) > 1e-9) & (np.maximum(w0, w1) > 0)
        if ok.any():
            out.append(np.concatenate([p0[ok], p1[ok], w0[ok, None], w1[ok, None], c.colors[i0][ok],
                                       c.colors[i0 + 1][ok]], axis=1))
    if not out:
        return np.zeros((0, SEGMENT_FLOATS), np.float32)
    arr = np.concatenate(out).astype(np.float32)
    return np.ascontiguousarray(arr[np.isfinite(arr).all(axis=1)])


# --------------------------------------------------------------------------------------------
# GL

_VS = """
#version 330
uniform mat4 mvp;
uniform mat4 light_mvp;
in vec3 in_pos; in vec3 in_normal; in vec3 in_color; in vec2 in_uv; in vec4 in_moss;
out vec3 v_pos; out vec3 v_normal; out vec3 v_color; out vec2 v_uv; out vec4 v_light; out vec4 v_moss;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_pos = in_pos; v_normal = in_normal; v_color = in_color; v_uv = in_uv; v_moss = in_moss;
    v_light = light_mvp * vec4(in_pos, 1.0);
}
"""

_VS_INSTANCED = """
#version 330
uniform mat4 mvp;
uniform mat4 light_mvp;
in vec3 in_pos; in vec3 in_normal; in vec3 in_color; in vec2 in_uv; in vec4 in_moss; in mat4 in_model;
in vec4 in_icolor;
out vec3 v_pos; out vec3 v_normal; out vec3 v_color; out vec2 v_uv; out vec4 v_light; out vec4 v_moss;
void main() {
    vec4 world = in_model * vec4(in_pos, 1.0);
    gl_Position = mvp * world;
    v_pos = world.xyz; v_normal = mat3(in_model) * in_normal; v_uv = in_uv; v_moss = in_moss;
    v_color = mix(in_color, in_icolor.rgb, in_icolor.a);  // a per-instance displayColor replaces the prototype's
    v_light = light_mvp * world;
}
"""

# Ivy stems: one instance per segment, a quad turned to the camera, at least min_w * distance wide.
_VS_CURVE = """
#version 330
uniform mat4 mvp;
uniform mat4 light_mvp;
uniform vec3 eye;
uniform float min_w;
in vec2 in_corner;
in vec3 in_p0; in vec3 in_p1; in vec2 in_w; in vec3 in_c0; in vec3 in_c1;
out vec3 v_pos; out vec3 v_normal; out vec3 v_color; out vec2 v_uv; out vec4 v_light; out vec4 v_moss;
void main() {
    float t = in_corner.x;
    vec3 p = mix(in_p0, in_p1, t);
    vec3 tang = in_p1 - in_p0;
    vec3 v = eye - p;
    vec3 side = cross(tang, v);
    float ls = length(side);
    side = ls > 0.0 ? side / ls : vec3(0.0);
    float w = max(mix(in_w.x, in_w.y, t), min_w * length(v));
    vec3 world = p + side * (0.5 * w * in_corner.y);
    gl_Position = mvp * vec4(world, 1.0);
    v_pos = world; v_normal = cross(side, tang); v_color = mix(in_c0, in_c1, t); v_uv = vec2(0.0);
    v_moss = vec4(0.0); v_light = light_mvp * vec4(world, 1.0);
}
"""

_FS = """
#version 330
uniform vec3 light_dir; uniform vec3 light_color; uniform vec3 eye; uniform vec3 up;
uniform sampler2DShadow shadow_map; uniform sampler2D tex; uniform bool use_tex;
uniform vec2 texel; uniform bool use_shadow;
uniform sampler2D depth_map; uniform bool use_ao; uniform vec2 viewport; uniform vec2 near_far;
uniform float ao_pixels;  // pixels per world unit at distance 1
in vec3 v_pos; in vec3 v_normal; in vec3 v_color; in vec2 v_uv; in vec4 v_light; in vec4 v_moss;
out vec4 f_color;
float linear_depth(float d) {
    float z = d * 2.0 - 1.0;
    return 2.0 * near_far.x * near_far.y / (near_far.y + near_far.x - z * (near_far.y - near_far.x));
}
// Soft ambient occlusion from the camera's depth map: the share of nearby screen samples
// (a disc about AO_RADIUS world units across) that lie in front of this point, fading with
// how far in front they are, so crevices and corners darken and open walls do not.
const float AO_RADIUS = 0.6;
float ambient_occlusion() {
    vec2 uv = gl_FragCoord.xy / viewport;
    float own = linear_depth(gl_FragCoord.z);
    float radius_px = clamp(ao_pixels * AO_RADIUS / own, 2.0, 60.0);
    // the depth this face would have at each sample: only what stands in front of the face's
    // own plane occludes (a wall seen at a slant does not darken itself)
    vec2 slope = vec2(dFdx(own), dFdy(own));
    float occluded = 0.0;
    const int N = 12;
    for (int i = 0; i < N; ++i) {
        float a = float(i) * 2.39996 + fract(sin(dot(gl_FragCoord.xy, vec2(12.9898, 78.233))) * 43758.5453) * 6.2832;
        float r = sqrt((float(i) + 0.5) / float(N)) * radius_px;
        vec2 offset = vec2(cos(a), sin(a)) * r;
        float other = linear_depth(texture(depth_map, uv + offset / viewport).r);
        float closer = own + clamp(dot(slope, offset), -AO_RADIUS, AO_RADIUS) - other;
        occluded += smoothstep(0.02, 0.12, closer) * (1.0 - smoothstep(AO_RADIUS, 2.0 * AO_RADIUS, closer));
    }
    return 1.0 - 0.75 * occluded / float(N);
}
void main() {
    vec3 n = v_normal;
    if (dot(n, n) < 1e-12) n = up;
    n = normalize(n);
    if (dot(n, eye - v_pos) < 0.0) n = -n;
    vec3 base = v_color;
    if (use_tex) base *= pow(texture(tex, v_uv).rgb, vec3(2.2));
    base = mix(base, v_moss.rgb, clamp(v_moss.a, 0.0, 1.0));
    float ndl = max(dot(n, -light_dir), 0.0);
    float lit = 1.0;
    if (use_shadow) {
        vec3 p = v_light.xyz / v_light.w * 0.5 + 0.5;
        if (p.x > 0.0 && p.x < 1.0 && p.y > 0.0 && p.y < 1.0 && p.z < 1.0) {
            float bias = 0.0015 + 0.004 * (1.0 - ndl);
            lit = 0.0;
            for (int i = -1; i <= 1; ++i)
                for (int j = -1; j <= 1; ++j)
                    lit += texture(shadow_map, vec3(p.xy + vec2(i, j) * texel, p.z - bias));
            lit /= 9.0;
        }
    }
    float hemi = 0.5 + 0.5 * dot(n, up);
    vec3 ambient = mix(vec3(0.32, 0.30, 0.27), vec3(0.58, 0.64, 0.74), hemi) * 0.5;
    float ao = use_ao ? ambient_occlusion() : 1.0;
    vec3 c = base * (ambient * ao + light_color * ndl * lit * 0.95 * mix(1.0, ao, 0.35));
    f_color = vec4(pow(clamp(c, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}
"""

_SHADOW_VS = """
#version 330
uniform mat4 light_mvp;
in vec3 in_pos;
void main() { gl_Position = light_mvp * vec4(in_pos, 1.0); }
"""
_SHADOW_VS_INSTANCED = """
#version 330
uniform mat4 light_mvp;
in vec3 in_pos; in mat4 in_model;
void main() { gl_Position = light_mvp * (in_model * vec4(in_pos, 1.0)); }
"""
_SHADOW_FS = """
#version 330
void main() { }
"""


def _gl(m: np.ndarray) -> bytes:
    return np.ascontiguousarray(m.T, dtype="f4").tobytes()


def create_context():
    """A headless OpenGL 3.3+ context through EGL, or a clear error saying what to install."""
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise RuinkitError(f"moderngl is not installed ({exc}); pip install moderngl") from None
    try:
        return moderngl.create_standalone_context(backend="egl")
    except Exception as exc:
        raise RuinkitError(f"no headless OpenGL (EGL) here: {exc}; install Debian's libegl1 and "
                           "libgl1-mesa-dri (make system-deps)") from None


@dataclass
class FrameStats:
    read_s: float = 0.0
    build_s: float = 0.0
    draw_s: float = 0.0
    readback_s: float = 0.0
    triangles: int = 0

    def add(self, other: "FrameStats") -> None:
        self.read_s += other.read_s
        self.build_s += other.build_s
        self.draw_s += other.draw_s
        self.readback_s += other.readback_s
        self.triangles = max(self.triangles, other.triangles)


class Renderer:
    """Draws :class:`SceneData` into (h, w, 3) uint8 images; one GL context, reused."""

    def __init__(self, width: int, height: int, samples: int = 4, shadow_size: int = 2048, lod: bool = True):
        import moderngl

        self.moderngl = moderngl
        self.width, self.height = int(width), int(height)
        self.lod = lod
        self.ctx = create_context()
        self.samples = max(0, min(int(samples), self.ctx.max_samples))
        if self.samples == 1:
            self.samples = 0
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self.prog_inst = ctx.program(vertex_shader=_VS_INSTANCED, fragment_shader=_FS)
        self.prog_curve = ctx.program(vertex_shader=_VS_CURVE, fragment_shader=_FS)
        self.shadow_prog = ctx.program(vertex_shader=_SHADOW_VS, fragment_shader=_SHADOW_FS)
        self.shadow_prog_inst = ctx.program(vertex_shader=_SHADOW_VS_INSTANCED, fragment_shader=_SHADOW_FS)
        self._quad = ctx.buffer(_QUAD.tobytes())
        size = (self.width, self.height)
        self.fbo_ms = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer(size, 4, samples=self.samples)],
            depth_attachment=ctx.depth_renderbuffer(size, samples=self.samples))
        self.fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, 4)]) if self.samples else self.fbo_ms
        self.shadow_size = int(shadow_size)
        self.shadow_tex = ctx.depth_texture((self.shadow_size, self.shadow_size))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.repeat_x = self.shadow_tex.repeat_y = False
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)
        # the camera's depth, for the soft ambient occlusion of the lit pass
        self.depth_tex = ctx.depth_texture(size)
        self.depth_tex.repeat_x = self.depth_tex.repeat_y = False
        self.depth_fbo = ctx.framebuffer(depth_attachment=self.depth_tex)
        self._textures: dict[str, object] = {}
        self._white = ctx.texture((1, 1), 3, b"\xff\xff\xff")

    def close(self) -> None:
        self.ctx.release()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _texture(self, path: str):
        tex = self._textures.get(path)
        if tex is None:
            from ruinkit.preview.images import read_image

            pixels = read_image(path, max_size=1024)
            tex = self.ctx.texture((pixels.shape[1], pixels.shape[0]), 3, np.ascontiguousarray(pixels[::-1]).tobytes())
            tex.build_mipmaps()
            tex.filter = (self.moderngl.LINEAR_MIPMAP_LINEAR, self.moderngl.LINEAR)
            self._textures[path] = tex
        return tex

    def render(self, data: SceneData, view: View, bounds=None) -> tuple[np.ndarray, FrameStats]:
        """The picture of ``data`` seen through ``view``: ((h, w, 3) uint8 top row first, stats)."""
        stats = FrameStats(triangles=data.triangle_count)
        t0 = _time.perf_counter()
        ctx = self.ctx
        aspect = self.width / self.height
        eye = view.eye
        px_per_unit = self.height / (2 * math.tan(view.fovy / 2))
        bounds = bounds or data.bounds()
        up = up_vector(data.up_axis)
        light_dir = data.light.direction if data.light is not None else default_sun(data.up_axis)
        light_color = data.light.color if data.light is not None else np.ones(3, np.float32)
        fmt = ("3f 3f 3f 2f 4f", "in_pos", "in_normal", "in_color", "in_uv", "in_moss")
        buffers, draws, shadow_draws = [], [], []  # draws: (program, vao, texture, instances)
        for key, arr in batches(data).items():
            vbo = ctx.buffer(arr)
            buffers.append(vbo)
            draws.append((self.prog, ctx.vertex_array(self.prog, [(vbo, *fmt)]), key, None))
            shadow_draws.append((ctx.vertex_array(self.shadow_prog, [(vbo, "3f 48x", "in_pos")]), None))
        for key, arr, mats in instance_batches(data, eye, px_per_unit, self.lod):
            vbo, ibo = ctx.buffer(arr), ctx.buffer(mats)
            buffers += [vbo, ibo]
            draws.append((self.prog_inst, ctx.vertex_array(self.prog_inst, [(vbo, *fmt),
                                                                            (ibo, "16f 4f/i", "in_model", "in_icolor")]),
                          key, len(mats)))
            shadow_draws.append((ctx.vertex_array(self.shadow_prog_inst, [(vbo, "3f 48x", "in_pos"),
                                                                          (ibo, "16f 16x/i", "in_model")]), len(mats)))
        segs = segments(data)
        if len(segs):
            sbo = ctx.buffer(segs)
            buffers.append(sbo)
            vao = ctx.vertex_array(self.prog_curve, [(self._quad, "2f", "in_corner"),
                                                     (sbo, "3f 3f 2f 3f 3f/i", "in_p0", "in_p1", "in_w", "in_c0", "in_c1")])
            draws.append((self.prog_curve, vao, None, len(segs)))
        stats.build_s = _time.perf_counter() - t0

        t0 = _time.perf_counter()
        mvp = view.projection(aspect) @ view.view
        light_mvp = np.eye(4)
        use_shadow = bounds is not None and bool(shadow_draws)
        if use_shadow:
            lo, hi = (np.asarray(b, float) for b in bounds)
            center, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
            light_up = up if abs(np.dot(up, light_dir)) < 0.95 else np.roll(up, 1)
            light_view = look_at(center - light_dir * 2 * radius, center, light_up)
            light_mvp = orthographic(-radius, radius, -radius, radius, radius * 0.5, radius * 3.5) @ light_view
            self.shadow_fbo.use()
            self.shadow_fbo.clear(depth=1.0)
            ctx.enable(self.moderngl.DEPTH_TEST)
            ctx.disable(self.moderngl.CULL_FACE)
            ctx.polygon_offset = (1.5, 4.0)
            for prog in (self.shadow_prog, self.shadow_prog_inst):
                prog["light_mvp"].write(_gl(light_mvp))
            for vao, instances in shadow_draws:
                vao.render(instances=instances) if instances else vao.render()
            ctx.polygon_offset = (0.0, 0.0)
        use_ao = bool(shadow_draws)
        if use_ao:  # the depth prepass: the shadow programs, seen from the camera
            self.depth_fbo.use()
            self.depth_fbo.clear(depth=1.0)
            ctx.enable(self.moderngl.DEPTH_TEST)
            for prog in (self.shadow_prog, self.shadow_prog_inst):
                prog["light_mvp"].write(_gl(mvp))
            for vao, instances in shadow_draws:
                vao.render(instances=instances) if instances else vao.render()
        self.fbo_ms.use()
        self.fbo_ms.clear(*SKY, 1.0, depth=1.0)
        ctx.enable(self.moderngl.DEPTH_TEST)
        for prog in (self.prog, self.prog_inst, self.prog_curve):
            uniforms = {"mvp": _gl(mvp), "light_mvp": _gl(light_mvp)}
            for name, value in uniforms.items():
                prog[name].write(value)
            values = {"light_dir": tuple(float(x) for x in light_dir), "light_color": tuple(float(x) for x in light_color),
                      "eye": tuple(float(x) for x in eye), "up": tuple(float(x) for x in up),
                      "texel": (1.0 / self.shadow_size, 1.0 / self.shadow_size), "use_shadow": use_shadow,
                      "shadow_map": 0, "tex": 1, "depth_map": 2, "use_ao": use_ao,
                      "viewport": (float(self.width), float(self.height)),
                      "near_far": (float(view.near), float(view.far)), "ao_pixels": float(px_per_unit)}
            for name, value in values.items():
                if name in prog:
                    prog[name].value = value
        self.prog_curve["min_w"].value = 1.2 / px_per_unit
        self.shadow_tex.use(location=0)
        self.depth_tex.use(location=2)
        for prog, vao, key, instances in draws:
            tex = self._texture(key) if key else self._white
            tex.use(location=1)
            if "use_tex" in prog:
                prog["use_tex"].value = bool(key)
            vao.render(instances=instances) if instances else vao.render()
        ctx.finish()
        stats.draw_s = _time.perf_counter() - t0

        t0 = _time.perf_counter()
        if self.samples:
            ctx.copy_framebuffer(self.fbo, self.fbo_ms)
        raw = self.fbo.read(components=3, alignment=1)
        image = np.frombuffer(raw, np.uint8).reshape(self.height, self.width, 3)[::-1].copy()
        for _, vao, _, _ in draws:
            vao.release()
        for vao, _ in shadow_draws:
            vao.release()
        for b in buffers:
            b.release()
        stats.readback_s = _time.perf_counter() - t0
        return image, stats


def default_sun(up_axis: str) -> np.ndarray:
    """Direction of a default afternoon sun (travelling down, from the viewer's left)."""
    d = np.array([0.35, 0.55, -1.0]) if up_axis != "Y" else np.array([0.35, -1.0, -0.55])
    return d / np.linalg.norm(d)
