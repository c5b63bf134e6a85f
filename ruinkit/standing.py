"""What stands, and what lies as rubble: the one reader of a ruin's mesh geometry.

Ivy climbs what stands, moss weathers it, vegetation grows on the rubble and in the roofless
rooms, the collapse rests on it: they all need the same thing, every visible mesh of the
composed stage as world-space triangles, with the year each fragment breaks loose and where
collapse leaves it. :class:`Standing` is that, read once with Usd into flat numpy arrays.
:func:`of` reads it for a processor's context and keeps it for the rest of the run, so that the
processors after collapse (which add curves, instancers and primvars, not meshes) share one
read. It is plain numpy data: it pickles, so a per-block task on another process or machine
can be given its block (:meth:`Standing.subset`).

Conventions: a *piece* is one Mesh prim (a fragment, or a mesh that is not fractured).
Matrices are USD's row-vector ones (``p_world = p @ M[:3, :3] + M[3, :3]``). ``rest`` is the
world transform at year 0 (where a fragment stood), ``end`` the one at the last time code (where
collapse leaves it). Faces are fanned from their first corner (exact for triangles, convex
quads and fracture's convex cells). What stands at year Y: pieces whose
``ruin:fragment:breakYear`` is absent, negative or later than Y (the fracture contract).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from ruinkit import tokens
from ruinkit.scene import walk_meshes

__all__ = ["Standing", "read", "of"]


@dataclass(frozen=True, eq=False)
class Standing:
    """Every visible mesh of a stage, as flat arrays (``p`` pieces, ``V`` points, ``F`` faces,
    ``I`` face-vertex indices, ``T`` fan triangles)."""

    paths: tuple  # (p,) str: the mesh prims, in traversal order
    sources: tuple  # (p,) str: a fragment's source part (``ruin:fragment:source``), else its own path
    buildings: tuple  # building paths that ``building`` indexes
    building: np.ndarray  # (p,) int64: index into ``buildings``, -1 when the piece is in none
    break_year: np.ndarray  # (p,) float64: year the piece breaks loose, inf never
    left_handed: np.ndarray  # (p,) bool: ``orientation = leftHanded``
    rest: np.ndarray  # (p, 4, 4) world matrices at year 0
    end: np.ndarray  # (p, 4, 4) world matrices at the last time code
    points: np.ndarray  # (V, 3) float64, each piece's own (local) points
    point_start: np.ndarray  # (p + 1,) int64: piece i owns points[point_start[i]:point_start[i+1]]
    counts: np.ndarray  # (F,) int64: faceVertexCounts, all pieces
    face_start: np.ndarray  # (p + 1,)
    indices: np.ndarray  # (I,) int64: faceVertexIndices, local to each piece
    index_start: np.ndarray  # (p + 1,)
    tri: np.ndarray  # (T, 3) int64 into ``points`` (global)
    tri_corner: np.ndarray  # (T, 3) int64 into ``indices`` (global): the face-vertex of each corner
    tri_face: np.ndarray  # (T,) int64: the face within its piece
    tri_piece: np.ndarray  # (T,) int64
    tri_start: np.ndarray  # (p + 1,)

    # ------------------------------------------------------------------ per piece
    def __len__(self) -> int:
        return len(self.paths)

    def index(self) -> dict:
        """prim path -> piece index."""
        return {p: i for i, p in enumerate(self.paths)}

    def of_building(self, path: str) -> np.ndarray:
        """Piece indices of the building at ``path`` (empty when it has none)."""
        if path not in self.buildings:
            return np.zeros(0, np.int64)
        return np.nonzero(self.building == self.buildings.index(path))[0]

    def under(self, path: str) -> np.ndarray:
        """Piece indices at or below the prim ``path``."""
        prefix = path.rstrip("/") + "/"
        return np.array([i for i, p in enumerate(self.paths) if p == path or p.startswith(prefix)], np.int64)

    def standing(self, year: float) -> np.ndarray:
        """(p,) bool: the piece still stands at ``year``."""
        return self.break_year > year

    def moved(self, tol: float = 0.0) -> np.ndarray:
        """(p,) bool: the piece's end pose differs from its rest pose by more than ``tol``
        (scene units) at one of its points: it fell and lies elsewhere."""
        out = np.zeros(len(self), bool)
        cand = np.nonzero(np.abs(self.end - self.rest).max(axis=(1, 2)) > 0)[0]
        if len(cand):
            pts, owner = self._points_of(cand)
            d = self._apply(pts, self.end, owner) - self._apply(pts, self.rest, owner)
            worst = np.zeros(len(self))
            np.maximum.at(worst, owner, np.abs(d).max(axis=1))
            out[cand] = worst[cand] > tol
        return out

    def piece_points(self, i: int) -> np.ndarray:
        return self.points[self.point_start[i]:self.point_start[i + 1]]

    def piece_faces(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(faceVertexCounts, faceVertexIndices) of piece ``i`` (indices local to it)."""
        return (self.counts[self.face_start[i]:self.face_start[i + 1]],
                self.indices[self.index_start[i]:self.index_start[i + 1]])

    # ------------------------------------------------------------------ world space
    def world_points(self, pose: str = "rest", pieces=None) -> np.ndarray:
        """(n, 3) world points of ``pieces`` (all when None), in piece order."""
        sel = np.arange(len(self)) if pieces is None else np.asarray(pieces, np.int64)
        pts, owner = self._points_of(sel)
        return self._apply(pts, self._pose(pose), owner)

    def triangles(self, pose: str = "rest", pieces=None, outward: bool = True) -> np.ndarray:
        """(t, 3, 3) world triangles of ``pieces`` (all when None), in piece order; with
        ``outward`` wound counter-clockwise seen from outside (left-handed meshes and mirroring
        transforms flipped), else as authored."""
        sel = np.arange(len(self)) if pieces is None else np.asarray(pieces, np.int64)
        tri_sel = self.tri_rows(sel)
        m = self._pose(pose)
        # every point of the pieces, each by its piece's matrix (no sort to find the used ones);
        # the triangles' global point indices then shift to their piece's place in ``world``
        pts, owner = self._points_of(sel)
        world = self._apply(pts, m, owner)
        shift = np.repeat(_starts(np.diff(self.point_start)[sel])[:-1] - self.point_start[sel],
                          np.diff(self.tri_start)[sel])
        tris = world[self.tri[tri_sel] + shift[:, None]]
        if outward and len(tris):
            mirrored = np.linalg.det(m[sel][:, :3, :3]) < 0  # once per piece, not per triangle
            flip = np.repeat(self.left_handed[sel] != mirrored, np.diff(self.tri_start)[sel])
            tris[flip] = tris[flip][:, ::-1]
        return tris

    def tri_rows(self, pieces) -> np.ndarray:
        """Rows of ``tri`` (and the other ``tri_*`` arrays) that belong to ``pieces``, in order."""
        return _ranges(self.tri_start, np.asarray(pieces, np.int64))

    def subset(self, pieces) -> "Standing":
        """The pieces given, as a Standing of their own (for a block's task)."""
        sel = np.asarray(pieces, np.int64)
        pt = _ranges(self.point_start, sel)
        fc = _ranges(self.face_start, sel)
        ix = _ranges(self.index_start, sel)
        tr = self.tri_rows(sel)
        n_pt = np.diff(self.point_start)[sel]
        n_ix = np.diff(self.index_start)[sel]
        n_tr = np.diff(self.tri_start)[sel]
        # global offsets move: shift each piece's rows by its new start minus its old one
        new_pt = _starts(n_pt)
        new_ix = _starts(n_ix)
        shift_pt = np.repeat(new_pt[:-1] - self.point_start[sel], n_tr)
        shift_ix = np.repeat(new_ix[:-1] - self.index_start[sel], n_tr)
        return Standing(
            tuple(self.paths[i] for i in sel), tuple(self.sources[i] for i in sel), self.buildings,
            self.building[sel], self.break_year[sel], self.left_handed[sel], self.rest[sel], self.end[sel],
            self.points[pt], new_pt, self.counts[fc], _starts(np.diff(self.face_start)[sel]),
            self.indices[ix], new_ix, self.tri[tr] + shift_pt[:, None], self.tri_corner[tr] + shift_ix[:, None],
            self.tri_face[tr], np.repeat(np.arange(len(sel)), n_tr), _starts(n_tr))

    # ------------------------------------------------------------------ helpers
    def _pose(self, pose: str) -> np.ndarray:
        if pose == "rest":
            return self.rest
        if pose == "end":
            return self.end
        raise ValueError(f"pose is 'rest' or 'end', not {pose!r}")

    def _points_of(self, pieces: np.ndarray):
        rows = _ranges(self.point_start, pieces)
        owner = np.repeat(pieces, np.diff(self.point_start)[pieces])
        return self.points[rows], owner

    @staticmethod
    def _apply(points: np.ndarray, mats: np.ndarray, owner: np.ndarray) -> np.ndarray:
        """Each point by its owner's matrix; grouped, so a piece costs one matmul."""
        out = np.empty_like(points)
        if not len(points):
            return out
        cuts = np.nonzero(np.diff(owner))[0] + 1
        bounds = np.concatenate([[0], cuts, [len(owner)]])
        for a, b in zip(bounds[:-1], bounds[1:]):
            m = mats[owner[a]]
            out[a:b] = points[a:b] @ m[:3, :3] + m[3, :3]
        return out


def _starts(sizes: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def _ranges(starts: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(starts[i], starts[i+1])`` for each i in ``pieces``."""
    if not len(pieces):
        return np.zeros(0, np.int64)
    lo, hi = starts[pieces], starts[pieces + 1]
    n = hi - lo
    first = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
    return first + np.arange(int(n.sum()))


def _fan(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangles of faces with these vertex counts: (corner positions (t, 3) into the
    face-vertex list, face of each triangle (t,))."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else np.zeros(0, np.int64)
    ntri = np.maximum(counts - 2, 0)
    face = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    s = starts[face]
    return np.stack([s, s + k + 1, s + k + 2], axis=1), face


def _meshes(stage: Usd.Stage, roots) -> list[tuple[Usd.Prim, list]]:
    """Visible, active Mesh prims (instance proxies included), not prototypes of a
    PointInstancer (it places them elsewhere) and not inside materials, each with its
    authored property names (:func:`ruinkit.scene.walk_meshes`)."""
    out, seen = [], set()
    starts = [stage.GetPseudoRoot()] if roots is None else [stage.GetPrimAtPath(r) for r in roots]
    for start in starts:
        if not start or not start.IsValid() or not start.IsActive():
            continue
        for p, names in walk_meshes(start, instance_proxies=True, skip_invisible=True, skip_materials=True):
            key = p.GetPath()
            if key not in seen:
                seen.add(key)
                out.append((p, names))
    return out


def read(stage: Usd.Stage, buildings=(), end_time: float | None = None, roots=None,
         time: float = 0.0) -> Standing:
    """Read every visible mesh under ``roots`` (prim paths; the whole stage when None).

    buildings : building prim paths (a piece belongs to the first that is its ancestor)
    end_time : the time code of the ``end`` pose (default: the stage's end time code)
    time : the time code of the ``rest`` pose (year 0)

    A mesh whose face lists do not fit its points (or whose points are not finite) is left
    out: readers of a ruin cannot do anything with it, and the processors that care (fracture,
    the pipeline's checks) report it by name.
    """
    t0 = Usd.TimeCode(time)
    t1 = Usd.TimeCode(stage.GetEndTimeCode() if end_time is None else end_time)
    c0, c1 = UsdGeom.XformCache(t0), UsdGeom.XformCache(t1)
    blds = tuple(buildings)
    prefixes = [b.rstrip("/") + "/" for b in blds]
    paths, sources, bidx, years, left, rest, end = [], [], [], [], [], [], []
    pts, cnts, idxs = [], [], []
    for prim, authored in _meshes(stage, roots):
        p = np.asarray(prim.GetAttribute("points").Get(t0) or [], np.float64).reshape(-1, 3)
        c = np.asarray(prim.GetAttribute("faceVertexCounts").Get(t0) or [], np.int64)
        ix = np.asarray(prim.GetAttribute("faceVertexIndices").Get(t0) or [], np.int64)
        path = str(prim.GetPath())
        year = np.inf
        if tokens.FRAGMENT_BREAK_YEAR in authored:
            v = prim.GetAttribute(tokens.FRAGMENT_BREAK_YEAR).Get(Usd.TimeCode.EarliestTime())
            if v is not None and np.isfinite(v) and v >= 0:
                year = float(v)
        src = path
        if tokens.FRAGMENT_SOURCE in authored:
            targets = prim.GetRelationship(tokens.FRAGMENT_SOURCE).GetTargets()
            if targets:
                src = str(targets[0])
        m0 = np.array(c0.GetLocalToWorldTransform(prim), np.float64).reshape(4, 4)
        m1 = np.array(c1.GetLocalToWorldTransform(prim), np.float64).reshape(4, 4) if year < np.inf else m0
        b = next((k for k, pre in enumerate(prefixes) if path.startswith(pre) or path == blds[k]), -1)
        paths.append(path)
        sources.append(src)
        bidx.append(b)
        years.append(year)
        left.append("orientation" in authored
                    and prim.GetAttribute("orientation").Get() == UsdGeom.Tokens.leftHanded)
        rest.append(m0)
        end.append(m1)
        pts.append(p)
        cnts.append(c)
        idxs.append(ix)
    keep = _readable(pts, cnts, idxs)
    if not keep.all():
        lists = (paths, sources, bidx, years, left, rest, end, pts, cnts, idxs)
        paths, sources, bidx, years, left, rest, end, pts, cnts, idxs = (
            [x for x, k in zip(lst, keep) if k] for lst in lists)
    return _assemble(paths, sources, blds, bidx, years, left, rest, end, pts, cnts, idxs)


def _readable(pts, cnts, idxs) -> np.ndarray:
    """(p,) bool: the piece has points, all finite, and faces whose counts are not negative,
    add up to its index list and index its points. Checked on the concatenated arrays at once."""
    n_pt = np.array([len(p) for p in pts], np.int64)
    n_fc = np.array([len(c) for c in cnts], np.int64)
    n_ix = np.array([len(i) for i in idxs], np.int64)
    ok = (n_pt > 0) & (n_fc > 0)
    if not len(ok):
        return ok
    owner_pt = np.repeat(np.arange(len(ok)), n_pt)
    owner_fc = np.repeat(np.arange(len(ok)), n_fc)
    owner_ix = np.repeat(np.arange(len(ok)), n_ix)
    points = np.concatenate(pts) if n_pt.sum() else np.zeros((0, 3))
    counts = np.concatenate(cnts) if n_fc.sum() else np.zeros(0, np.int64)
    indices = np.concatenate(idxs) if n_ix.sum() else np.zeros(0, np.int64)
    ok &= np.bincount(owner_pt, weights=~np.isfinite(points).all(axis=1), minlength=len(ok)) == 0
    ok &= np.bincount(owner_fc, weights=counts < 0, minlength=len(ok)) == 0
    ok &= np.bincount(owner_fc, weights=counts, minlength=len(ok)) == n_ix
    ok &= np.bincount(owner_ix, weights=(indices < 0) | (indices >= n_pt[owner_ix]), minlength=len(ok)) == 0
    return ok


def _assemble(paths, sources, blds, bidx, years, left, rest, end, pts, cnts, idxs) -> Standing:
    n_pt = np.array([len(p) for p in pts], np.int64)
    n_fc = np.array([len(c) for c in cnts], np.int64)
    n_ix = np.array([len(i) for i in idxs], np.int64)
    point_start, face_start, index_start = _starts(n_pt), _starts(n_fc), _starts(n_ix)
    counts = np.concatenate(cnts) if cnts else np.zeros(0, np.int64)
    indices = np.concatenate(idxs) if idxs else np.zeros(0, np.int64)
    # one fan over every face of every piece: corners index the global face-vertex list
    corner, face = _fan(counts)
    face_piece = np.repeat(np.arange(len(paths)), n_fc)
    tri_piece = face_piece[face] if len(face) else np.zeros(0, np.int64)
    tri_face = face - face_start[tri_piece] if len(face) else np.zeros(0, np.int64)
    tri = indices[corner] + point_start[tri_piece][:, None] if len(corner) else np.zeros((0, 3), np.int64)
    n_tr = np.bincount(tri_piece, minlength=len(paths)).astype(np.int64)
    eye = np.zeros((0, 4, 4))
    return Standing(
        tuple(paths), tuple(sources), blds, np.asarray(bidx, np.int64), np.asarray(years, np.float64),
        np.asarray(left, bool), np.asarray(rest) if rest else eye, np.asarray(end) if end else eye,
        np.concatenate(pts) if pts else np.zeros((0, 3)), point_start, counts, face_start, indices,
        index_start, tri.astype(np.int64), corner.astype(np.int64), tri_face.astype(np.int64),
        tri_piece.astype(np.int64), _starts(n_tr))


# ---------------------------------------------------------------------------------- the run cache

_KEY = "ruinkit.standing"
#: ``ctx.shared`` key of the seconds spent reading (the pipeline books them to the step that
#: read first, apart from the processor's own work: the later processors reuse the read)
SECONDS_KEY = "ruinkit.standing.seconds"
#: properties whose change can move, reshape, hide or show a mesh (or mark it broken)
_GEOMETRY_PROPS = {"points", "faceVertexCounts", "faceVertexIndices", "orientation", "visibility",
                   "purpose", "xformOpOrder", tokens.FRAGMENT_BREAK_YEAR, tokens.FRAGMENT_SOURCE}
_COMPOSITION_FIELDS = ("active", "references", "payload", "inheritPaths", "specializes", "variantSelection",
                       "instanceable")


@dataclass
class _Entry:
    standing: Standing
    layers: frozenset  # identifiers of the layers whose content the read saw (edit target excluded)


def of(ctx, roots=None) -> Standing:
    """The standing geometry of ``ctx``'s stage, read once per run and shared by processors.

    The read is kept in ``ctx.shared`` (one dict for the whole run, given by the pipeline) with
    the layers it saw. A later processor gets the same object unless a layer composed since
    (the layers of the processors in between, the edit target of the reader included) authors
    something that changes mesh geometry: a new Mesh (not a PointInstancer's prototype), or
    points, topology, orientation, visibility, purpose, transform ops, break years or
    composition arcs on a read mesh or one of its ancestors. Processors that only add curves,
    instancers, primvars or materials (ivy, moss, vegetation) keep it valid.
    """
    cache = getattr(ctx, "shared", None)
    key = (_KEY, float(ctx.timeline.end), tuple(b.path for b in ctx.scene.buildings),
           None if roots is None else tuple(roots))
    stage = ctx.stage
    if cache is not None and key in cache and _still_valid(cache[key], stage):
        entry = cache[key]
        # the layers just checked are finished processors' layers: the next call need not look again
        edit = stage.GetEditTarget().GetLayer()
        entry.layers = frozenset(lyr.identifier for lyr in stage.GetLayerStack(False) if lyr is not edit)
        return entry.standing
    t0 = time.perf_counter()
    standing = read(stage, [b.path for b in ctx.scene.buildings], end_time=float(ctx.timeline.end), roots=roots,
                    time=float(ctx.timeline.timecode(0.0)))
    if cache is not None:
        cache[SECONDS_KEY] = cache.get(SECONDS_KEY, 0.0) + time.perf_counter() - t0
        edit = stage.GetEditTarget().GetLayer()
        cache[key] = _Entry(standing, frozenset(lyr.identifier for lyr in stage.GetLayerStack(False)
                                                if lyr is not edit))
    return standing


def _still_valid(entry: _Entry, stage: Usd.Stage) -> bool:
    current = stage.GetLayerStack(False)
    ids = {lyr.identifier for lyr in current}
    if not entry.layers <= ids:
        return False  # a layer it read was removed
    changed = [lyr for lyr in current if lyr.identifier not in entry.layers]
    if not changed:
        return True
    ancestors = None
    for layer in changed:
        for path in _geometry_edits(layer):
            if path is True:
                return False
            if ancestors is None:
                ancestors = _ancestor_set(entry.standing.paths)
            if path in ancestors:
                return False
    return True


def _ancestor_set(paths) -> set:
    out = set()
    for p in paths:
        while p and p not in out:
            out.add(p)
            p = p.rsplit("/", 1)[0]
    return out


def _geometry_edits(layer: Sdf.Layer):
    """Prim paths (str) in ``layer`` whose specs can change read geometry; ``True`` for a new
    Mesh outside a PointInstancer (it could be anywhere)."""
    out = []

    def visit(path: Sdf.Path):
        if path.IsPropertyPath():
            name = path.name
            if name in _GEOMETRY_PROPS or name.startswith("xformOp:"):
                out.append(str(path.GetPrimPath()))
            return
        if not path.IsPrimPath():
            return
        spec = layer.GetPrimAtPath(path)
        if spec is None:
            return
        if spec.typeName == "Mesh" and spec.specifier == Sdf.SpecifierDef:
            p = path.GetParentPath()
            inside_instancer = False
            while p != Sdf.Path.absoluteRootPath and not p.isEmpty:
                parent = layer.GetPrimAtPath(p)
                if parent is not None and parent.typeName == "PointInstancer":
                    inside_instancer = True
                    break
                p = p.GetParentPath()
            if not inside_instancer:
                out.append(True)
                return
        if any(spec.HasInfo(f) for f in _COMPOSITION_FIELDS):
            out.append(str(path))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return out
