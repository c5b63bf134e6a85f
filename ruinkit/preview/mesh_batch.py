"""Static Mesh prims read together: how the preview reads the thousands of fracture fragments
of a ruin in a fraction of a second.

Read prim by prim, a mesh costs a fixed Python and numpy overhead (about 0.4 ms: most of a
frame of the sample town with its ~10k fragments). :class:`MeshBatch` pays it once: one pass of
Usd calls per prim collects the arrays (points, faces, material bindings in one batched call,
the primvars the preview shows), and every numpy step (triangulation, material groups,
per-corner colours and uvs, world transforms) runs once over all prims together. Each prim
still becomes one :class:`~ruinkit.preview.scene_data.MeshPiece` per bound material, in the
same order and with the same values as the prim-by-prim path; the pieces' arrays are views
into the batch's buffers.

Only prims whose points and topology do not vary over time go into a batch; the others stay
on SceneReader's prim-by-prim path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade

from ruinkit.errors import RuinkitError
from ruinkit.preview import moss_mask

# primvar interpolation -> which local index a corner reads (-1: the primvar is not used)
_CONSTANT, _UNIFORM, _VERTEX, _FACE_VARYING = 0, 1, 2, 3
_INTERP = {UsdGeom.Tokens.constant: _CONSTANT, UsdGeom.Tokens.uniform: _UNIFORM,
           UsdGeom.Tokens.vertex: _VERTEX, UsdGeom.Tokens.varying: _VERTEX,
           UsdGeom.Tokens.faceVarying: _FACE_VARYING}
_MOSS_TYPES = (Sdf.ValueTypeNames.Float, Sdf.ValueTypeNames.Double)
_TOPOLOGY = ("points", "faceVertexCounts", "faceVertexIndices")


@dataclass
class _Primvar:
    """A primvar of one prim: the attribute and how to read it."""

    attr: Usd.Attribute
    interp: int  # one of _CONSTANT ... _FACE_VARYING, -1 when unknown
    varies: bool
    indexed: bool  # it has an indices attribute: read flattened
    values: np.ndarray | None = None  # cached when it does not vary

    @classmethod
    def of(cls, attr: Usd.Attribute, props, varies: bool | None = None) -> "_Primvar":
        """The primvar ``attr`` of a prim whose authored property names are ``props``; ``varies``
        given skips asking USD (a value without samples reads as None: no primvar)."""
        interp = attr.GetMetadata("interpolation") or UsdGeom.Tokens.constant
        varies = attr.ValueMightBeTimeVarying() if varies is None else varies
        return cls(attr, _INTERP.get(interp, -1), varies, f"{attr.GetName()}:indices" in props)

    def read(self, time, width: int) -> np.ndarray | None:
        """(k, width) float32 values at ``time``, or None when there are none."""
        if self.values is not None:
            return self.values
        value = UsdGeom.Primvar(self.attr).ComputeFlattened(time) if self.indexed else self.attr.Get(time)
        values = None if value is None or not len(value) else np.asarray(value, np.float32).reshape(-1, width)
        if not self.varies:
            self.values = values
        return values


class MeshBatch:
    """Static Mesh prims (local space), triangulated and grouped by material once.

    Triangles are stored prim after prim and, within a prim, material group after material
    group (the faces not in a subset first, then each GeomSubset in order), so every piece is a
    contiguous range of the buffers.

    prims : Usd.Prim Mesh prims; those whose points or topology vary over time are left out
        (``index`` maps the paths of those taken to their position in the batch)
    time : the time code the static arrays are read at
    """

    def __init__(self, prims: list[Usd.Prim], time):
        self.prims, points, counts, indices, names = [], [], [], [], []
        for prim in prims:
            topology = [prim.GetAttribute(name) for name in _TOPOLOGY]
            if any(attr.ValueMightBeTimeVarying() for attr in topology):
                continue
            self.prims.append(prim)
            points.append(_array(topology[0].Get(time), np.float64, 3))
            counts.append(_array(topology[1].Get(time), np.int64))
            indices.append(_array(topology[2].Get(time), np.int64))
            names.append(prim.GetAuthoredPropertyNames())
        self.paths = [str(p.GetPath()) for p in self.prims]
        self.index = {path: i for i, path in enumerate(self.paths)}
        n = len(self.prims)
        self.n_points = np.array([len(p) for p in points], np.int64)
        self.n_faces = np.array([len(c) for c in counts], np.int64)
        self.n_fv = np.array([len(i) for i in indices], np.int64)
        self.point_start = _starts(self.n_points)
        self._face_start, fv_start = _starts(self.n_faces), _starts(self.n_fv)
        face_start = self._face_start
        self.local_points = np.concatenate(points) if n else np.zeros((0, 3))
        all_counts = np.concatenate(counts) if n else np.zeros(0, np.int64)
        all_indices = np.concatenate(indices) if n else np.zeros(0, np.int64)
        self.point_prim = np.repeat(np.arange(n), self.n_points)
        self._check(all_counts, all_indices, fv_start)

        from ruinkit.preview.scene_data import fan_triangulate

        corner, tri_face = fan_triangulate(all_counts)
        tri_prim = np.repeat(np.arange(n), self.n_faces)[tri_face]
        rank = self._groups(tri_face)
        order = np.lexsort((rank, tri_prim))  # stable: a group keeps its faces' order
        corner, tri_face, tri_prim, rank = corner[order], tri_face[order], tri_prim[order], rank[order]
        self.tri_prim = tri_prim
        self.tri_points = all_indices[corner].astype(np.int32)  # local point indices of each prim
        self.tri_fv = corner - fv_start[tri_prim][:, None]
        self.tri_face = tri_face - face_start[tri_prim]
        # pieces: runs of (prim, group)
        change = np.flatnonzero((np.diff(tri_prim) != 0) | (np.diff(rank) != 0)) + 1
        starts = np.concatenate([[0], change]) if len(tri_prim) else np.zeros(0, np.int64)
        ends = np.concatenate([change, [len(tri_prim)]]) if len(tri_prim) else np.zeros(0, np.int64)
        self.piece_prim, self.piece_start, self.piece_end = tri_prim[starts], starts, ends
        self.piece_material = [self._group_materials[p][r] for p, r in zip(tri_prim[starts], rank[starts])]
        self.pieces_of_prim = np.bincount(self.piece_prim, minlength=n)
        # the same as python lists (for the per-piece loops), the materials' paths ("" for none)
        # and the pieces' names: the prim's path, with the material's name after a colon where
        # the prim has several pieces
        self._piece_prim, self._piece_start = self.piece_prim.tolist(), self.piece_start.tolist()
        self._piece_end = self.piece_end.tolist()
        self._material_paths = [str(m.GetPath()) if m else "" for m in self.piece_material]
        several = (self.pieces_of_prim > 1).tolist()
        self.piece_names = [f"{self.paths[i]}:{(m or 'default').rsplit('/', 1)[-1]}" if several[i] else self.paths[i]
                            for i, m in zip(self._piece_prim, self._material_paths)]

        self._names = names
        self.display: list[_Primvar | None] = [None] * n
        self.moss: list[_Primvar | None] = [None] * n
        self.mask: list[tuple | None] = [None] * n  # (start, rate) _Primvar of a static moss mask
        self._mask_corners = None  # (T, 3, 2) start and rate per corner, (n,) prim has them
        self.prim_moss: list = [None] * n
        self._uv_primvars: dict[str, list] = {}
        for i, (prim, props) in enumerate(zip(self.prims, names)):
            self._read_primvars(i, prim, props)

    # static read ---------------------------------------------------------------------------
    def _check(self, counts, indices, fv_start) -> None:
        n = len(self.prims)
        sums = np.bincount(np.repeat(np.arange(n), self.n_faces), weights=counts, minlength=n)
        bad = sums != self.n_fv
        if len(indices):
            fv_prim = np.repeat(np.arange(n), self.n_fv)
            wrong = (indices < 0) | (indices >= self.n_points[fv_prim])
            bad |= np.bincount(fv_prim[wrong], minlength=n) > 0
        if bad.any():
            raise RuinkitError(f"{self.paths[int(np.argmax(bad))]}: faceVertexCounts/faceVertexIndices do not "
                               "match its points")

    def _groups(self, tri_face: np.ndarray) -> np.ndarray:
        """Material groups: (t,) rank of each triangle's group within its prim (0: the prim's own
        binding, k: the k-th GeomSubset) from the triangles' faces (batch-wide numbers); sets
        ``self._group_materials[prim][rank]``."""
        subsets = [UsdShade.MaterialBindingAPI(p).GetMaterialBindSubsets() if p.GetChildren() else []
                   for p in self.prims]
        flat = [s.GetPrim() for ss in subsets for s in ss]
        bound = list(UsdShade.MaterialBindingAPI.ComputeBoundMaterials(self.prims)[0]) if self.prims else []
        bound_subsets = list(UsdShade.MaterialBindingAPI.ComputeBoundMaterials(flat)[0]) if flat else []
        self._group_materials = [[m] for m in bound]
        owner = np.zeros(int(self.n_faces.sum()), np.int64)  # per face: 0 or the rank of its subset
        if flat:
            subset_prim = np.repeat(np.arange(len(self.prims)), [len(ss) for ss in subsets])
            subset_rank = np.concatenate([np.arange(1, len(ss) + 1) for ss in subsets if ss])
            indices = [_array(s.GetAttribute("indices").Get(), np.int64) for s in flat]
            of_subset = np.repeat(np.arange(len(flat)), [len(i) for i in indices])
            faces = np.concatenate(indices)
            prim = subset_prim[of_subset]
            ok = (faces >= 0) & (faces < self.n_faces[prim])
            faces, of_subset = faces[ok] + self._face_start[prim[ok]], of_subset[ok]
            for r in range(1, int(subset_rank.max()) + 1):  # later subsets win, as prim by prim
                sel = subset_rank[of_subset] == r
                owner[faces[sel]] = r
            for i, m in zip(subset_prim, bound_subsets):
                self._group_materials[i].append(m)
        return owner[tri_face]

    def _read_primvars(self, i: int, prim: Usd.Prim, props) -> None:
        """displayColor, the static moss mask (``ruin:moss:start`` and ``:rate``) or else the
        first float primvar with "moss" in its name (coverage, read at every time code), and
        ``ruin:moss:color`` of prim ``i``."""
        if all(name in props for name in moss_mask.MASK_NAMES):
            self.mask[i] = tuple(_Primvar.of(prim.GetAttribute(name), props, varies=False)
                                 for name in moss_mask.MASK_NAMES)
        for name in props:
            if self.mask[i] is not None:
                break
            if moss_mask.is_mask(name):
                continue
            if name.startswith("primvars:") and not name.endswith(":indices") and "moss" in name[9:].lower():
                attr = prim.GetAttribute(name)
                if attr.GetTypeName().scalarType in _MOSS_TYPES:
                    self.moss[i] = _Primvar.of(attr, props, varies=True)
                    break
        if "primvars:displayColor" in props:
            self.display[i] = _Primvar.of(prim.GetAttribute("primvars:displayColor"), props)
        if "ruin:moss:color" in props:
            attr = prim.GetAttribute("ruin:moss:color")
            if attr.HasAuthoredValue():
                self.prim_moss[i] = attr.Get()

    def _uv_of(self, i: int, name: str) -> _Primvar | None:
        pvs = self._uv_primvars.get(name)
        if pvs is None:
            pvs = self._uv_primvars[name] = [False] * len(self.prims)
        if pvs[i] is False:
            pvs[i] = None
            if f"primvars:{name}" in self._names[i]:  # read once, as the prim-by-prim path does
                pvs[i] = _Primvar.of(self.prims[i].GetAttribute(f"primvars:{name}"), self._names[i], varies=False)
        return pvs[i]

    # per time --------------------------------------------------------------------------------
    def _corners(self, values: list, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-prim primvar values -> ((T, 3, width) float32 per corner, (n,) bool prim has them).

        ``values`` : per prim, None or (k, width) values with their interpolation code."""
        n = len(self.prims)
        items = [(i, len(item[0]), item[1]) for i, item in enumerate(values) if item is not None]
        present, sizes, interp = (np.array(column, np.int64).reshape(-1) for column in zip(*items)) if items else \
            (np.zeros(0, np.int64),) * 3
        expected = np.select([interp == _CONSTANT, interp == _UNIFORM, interp == _VERTEX, interp == _FACE_VARYING],
                             [sizes, self.n_faces[present], self.n_points[present], self.n_fv[present]], -1)
        ok = (sizes > 0) & (sizes == expected)
        code = np.full(n, -1, np.int64)
        code[present[ok]] = interp[ok]
        offset = np.zeros(n, np.int64)
        offset[present[ok]] = _starts(sizes[ok])
        chunks = [values[i][0] for i in present[ok].tolist()]
        out = np.zeros((len(self.tri_prim), 3, width), np.float32)
        if not chunks:
            return out, code >= 0
        all_values = np.concatenate(chunks)
        tri_code = code[self.tri_prim]
        local = np.zeros((len(self.tri_prim), 3), np.int64)
        for interp, index in ((_UNIFORM, self.tri_face[:, None]), (_VERTEX, self.tri_points),
                              (_FACE_VARYING, self.tri_fv)):
            sel = tri_code == interp
            local[sel] = np.broadcast_to(index, local.shape)[sel]
        sel = tri_code >= 0
        out[sel] = all_values[local[sel] + offset[self.tri_prim[sel]][:, None]]
        return out, code >= 0

    def pieces(self, reader, worlds: np.ndarray, wanted: np.ndarray, time) -> list[list]:
        """World-space :class:`MeshPiece` lists of the prims ``wanted`` (batch indices), each as
        the prim-by-prim path makes them (see ``SceneReader._mesh_pieces``).

        worlds : (n, 4, 4) float64 row-vector local-to-world matrices of every prim in the batch
        reader : the SceneReader (its material cache)
        """
        from ruinkit.preview.scene_data import DEFAULT_MOSS_COLOR, MeshPiece

        n, prim_of = len(self.prims), self.piece_prim
        want = np.zeros(n, bool)
        want[np.asarray(wanted, np.int64)] = True
        first = dict(zip(self._material_paths, self.piece_material))  # one UsdShade.Material per path
        mats = {key: reader._material(m, time) for key, m in first.items()}
        piece_mats = [mats[key] for key in self._material_paths]

        uvs = {}  # st name -> (corners, prim has them)
        for name in {m.st_name for m in piece_mats if m.texture}:
            wanted_uv = want & (np.bincount(prim_of, weights=[bool(m.texture) and m.st_name == name
                                                              for m in piece_mats], minlength=n) > 0)
            corners, has = self._corners(
                [(v, pv.interp) if need and (pv := self._uv_of(i, name)) is not None
                 and (v := pv.read(time, 2)) is not None else None for i, need in enumerate(wanted_uv.tolist())], 2)
            uvs[name] = (corners, has.tolist())
        on_texture = [bool(m.texture) and uvs[m.st_name][1][i] for i, m in zip(self._piece_prim, piece_mats)]

        # displayColor: read where the prim-by-prim path reads it (a piece has no texture) and a
        # piece could show it; moss likewise, below, once it is known which pieces mix it in
        varies = [d is not None and d.varies for d in self.display]
        untextured = np.bincount(prim_of, weights=[not m.texture for m in piece_mats], minlength=n)
        could_show = np.bincount(prim_of, minlength=n, weights=[
            not tex and (varies[i] or m.uses_display or m.path is None)
            for i, m, tex in zip(self._piece_prim, piece_mats, on_texture)])
        need_display = want & (untextured > 0) & (could_show > 0)
        display, has_display = self._corners(
            [(v, d.interp) if need and d is not None and (v := d.read(time, 3)) is not None else None
             for need, d in zip(need_display.tolist(), self.display)], 3)
        display_varies = (np.array(varies, bool) & has_display).tolist()
        has_display_ = has_display.tolist()

        # colour source of each piece: its texture (tinted), the displayColor or the diffuse
        # colour; moss is mixed over the last two and over textures without moss baked in
        base = np.empty((len(piece_mats), 3), np.float32)
        from_display = np.zeros(len(piece_mats), bool)
        blend = [True] * len(piece_mats)
        for j, (i, mat) in enumerate(zip(self._piece_prim, piece_mats)):
            if on_texture[j]:
                base[j], blend[j] = mat.tex_scale, not mat.texture_baked
            elif has_display_[i] and (display_varies[i] or mat.uses_display or mat.path is None):
                from_display[j], blend[j] = True, not display_varies[i]
            else:
                base[j] = mat.diffuse
        count = np.maximum(self.pieces_of_prim, 1)
        n_baked = np.bincount(prim_of, weights=[bool(m.texture and m.texture_baked) for m in piece_mats], minlength=n)
        path_reads_moss = ~((n_baked == count) | (np.array(varies, bool) & (untextured == count)))
        need_moss = want & path_reads_moss & (np.bincount(prim_of, weights=blend, minlength=n) > 0)
        moss, has_moss = self._corners(
            [(v, d.interp) if need and d is not None and (v := d.read(time, 1)) is not None else None
             for need, d in zip(need_moss.tolist(), self.moss)], 1)
        moss = np.clip(moss[..., 0], 0.0, 1.0)
        lengths = self.piece_end - self.piece_start
        if any(m is not None for m in self.mask):
            # static masks: coverage at each piece's material year (no year: no moss)
            mask, has_mask = self._static_masks(time)
            year = np.array([np.nan if m.moss_year is None else m.moss_year for m in piece_mats], np.float64)
            tri_year = np.repeat(year, lengths)
            on = has_mask[self.tri_prim] & np.isfinite(tri_year)
            if on.any():
                moss[on] = moss_mask.coverage(mask[on, :, 0], mask[on, :, 1], tri_year[on, None])
            has_moss = has_moss | has_mask
        colors = np.repeat(base, lengths, axis=0)[:, None, :].repeat(3, axis=1)
        tri_display = np.repeat(from_display, lengths)
        colors[tri_display] = display[tri_display]

        world_points = self._world_points(worlds)
        out: list[list] = [[] for _ in range(n)]
        default_moss = np.asarray(DEFAULT_MOSS_COLOR, np.float32)
        want_, has_moss_ = want.tolist(), has_moss.tolist()
        point_start, point_end = self.point_start.tolist(), (self.point_start + self.n_points).tolist()
        points = None
        for j, (i, a, b, name, mat) in enumerate(zip(self._piece_prim, self._piece_start, self._piece_end,
                                                     self.piece_names, piece_mats)):
            if not want_[i]:
                continue
            if not out[i]:  # the prim's pieces share one view of its points
                points = world_points[point_start[i]:point_end[i]]
            moss_src = mat.moss_color if mat.moss_color is not None else self.prim_moss[i]
            moss_color = default_moss.copy() if moss_src is None else np.asarray(moss_src, np.float32)
            uv = uvs[mat.st_name][0][a:b] if on_texture[j] else None
            out[i].append(MeshPiece(name, points, self.tri_points[a:b],
                                    colors[a:b], uv, mat.texture if uv is not None else None, mat.path,
                                    mat.diffuse, mat.opacity,
                                    corner_moss=moss[a:b] if blend[j] and has_moss_[i] else None,
                                    moss_color=moss_color))
        return out

    def _static_masks(self, time) -> tuple[np.ndarray, np.ndarray]:
        """((T, 3, 2) moss start and rate per corner, (n,) prim has a mask), read once."""
        if self._mask_corners is None:
            parts, has = [], None
            for k in range(2):
                corners, present = self._corners(
                    [(v, pair[k].interp) if pair is not None and (v := pair[k].read(time, 1)) is not None else None
                     for pair in self.mask], 1)
                parts.append(corners[..., 0])
                has = present if has is None else has & present
            self._mask_corners = (np.stack(parts, axis=-1), has)
        return self._mask_corners

    def _world_points(self, worlds: np.ndarray) -> np.ndarray:
        """(P, 3) float64 every prim's points through its own (row-vector) matrix."""
        m = np.asarray(worlds, np.float64)[self.point_prim]
        return np.einsum("pi,pij->pj", self.local_points, m[:, :3, :3]) + m[:, 3, :3]


def _array(value, dtype, width: int | None = None) -> np.ndarray:
    if value is None:
        return np.zeros((0, width) if width else 0, dtype)
    a = np.asarray(value, dtype=dtype)
    return a.reshape(-1, width) if width else a.reshape(-1)


def _starts(sizes: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64) if len(sizes) else np.zeros(0, np.int64)
