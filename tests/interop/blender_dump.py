"""Run under Blender's Python module (bpy 5.0): import a USD file with bpy.ops.wm.usd_import and
dump, at the given frames, what Blender made of it, as JSON.

    python blender_dump.py RUIN.usda OUT.json FRAME [FRAME ...]

Per frame: every mesh/curves/point cloud object's world matrix (row-major, Blender's column-
vector convention), curve point positions and radii, point-instance world matrices per
instancer, and float mesh attributes whose name contains "moss". Objects are keyed by their
USD prim path where Blender records it (the Transform Cache constraint and Mesh Sequence Cache
modifier carry ``object_path``) and always by their parent chain of names.

This is a test tool: Blender is GPL-3 and never a dependency of ruinkit.
"""

import json
import re
import sys
import time

import bpy


def chain(ob):
    names = []
    while ob is not None:
        names.append(re.sub(r"\.\d{3}$", "", ob.name))
        ob = ob.parent
    return "/".join(reversed(names))


def usd_path(ob):
    for c in ob.constraints:
        if c.type == "TRANSFORM_CACHE" and c.object_path:
            return c.object_path
    for m in ob.modifiers:
        if m.type == "MESH_SEQUENCE_CACHE" and m.object_path:
            return m.object_path
    return None


def matrix(m):
    return [[float(x) for x in row] for row in m]


def main(argv):
    path, out = argv[0], argv[1]
    frames = [float(f) for f in argv[2:]]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    t0 = time.perf_counter()
    result = bpy.ops.wm.usd_import(filepath=path)
    import_s = time.perf_counter() - t0
    if "FINISHED" not in result:
        raise SystemExit(f"usd_import failed: {result}")
    scene = bpy.context.scene
    objects = [ob for ob in bpy.data.objects if ob.type in ("MESH", "CURVES", "POINTCLOUD")]
    meta = {ob.name: {"chain": chain(ob), "usd_path": usd_path(ob), "type": ob.type} for ob in objects}
    dump = {"import_seconds": import_s, "objects": meta, "frames": {}}
    for f in frames:
        whole = int(f // 1)
        scene.frame_set(whole, subframe=f - whole)
        dg = bpy.context.evaluated_depsgraph_get()
        frame = {"matrices": {}, "curves": {}, "moss": {}, "instances": {}}
        for ob in objects:
            ev = ob.evaluated_get(dg)
            frame["matrices"][ob.name] = matrix(ev.matrix_world)
            if ob.type == "CURVES":
                data = ev.data
                pos = data.attributes["position"].data
                rad = data.attributes["radius"].data if "radius" in data.attributes else []
                frame["curves"][ob.name] = {
                    "points": [list(p.vector) for p in pos],
                    "radius": [r.value for r in rad],
                    "counts": [c.points_length for c in data.curves],
                }
            elif ob.type == "MESH":
                for attr in ev.data.attributes:
                    if "moss" in attr.name.lower() and attr.data_type == "FLOAT":
                        frame["moss"][ob.name] = {"name": attr.name, "domain": attr.domain,
                                                  "values": [d.value for d in attr.data]}
        for inst in dg.object_instances:
            if inst.is_instance and inst.parent is not None:
                key = inst.parent.original.name
                frame["instances"].setdefault(key, []).append(matrix(inst.matrix_world))
        dump["frames"][repr(f)] = frame
    with open(out, "w") as fh:
        json.dump(dump, fh)


if __name__ == "__main__":
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    main(args)
