"""Runs under Blender's Python module (bpy 5.0), never imported by ruinkit itself:

    python blender_script.py JOB.json

JOB: {"ruin", "frames": [time codes], "outputs": [png paths], "width", "height",
"engine": "workbench"|"eevee"|"cycles", "samples", "camera_to_world": 4x4 (column-vector),
"fovy" (radians), "near", "far", "sun": [x, y, z] direction the light travels, or null}.
"""

import json
import math
import sys

import bpy
from mathutils import Matrix, Vector


def main(job_path: str) -> None:
    with open(job_path) as fh:
        job = json.load(fh)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.wm.usd_import(filepath=job["ruin"])
    if "FINISHED" not in result:
        raise SystemExit(f"usd_import failed: {result}")
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = job["width"], job["height"]
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"  # the default renderer's sRGB look, not AgX
    world = bpy.data.worlds.new("ruinkit-sky")
    world.color = (0.74, 0.80, 0.86)
    world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs[0].default_value = (0.74, 0.80, 0.86, 1.0)
        bg.inputs[1].default_value = 0.35
    scene.world = world

    cam_data = bpy.data.cameras.new("ruinkit-camera")
    cam_data.sensor_fit = "VERTICAL"
    cam_data.angle_y = job["fovy"]
    cam_data.clip_start, cam_data.clip_end = job["near"], job["far"]
    cam = bpy.data.objects.new("ruinkit-camera", cam_data)
    cam.matrix_world = Matrix(job["camera_to_world"])
    scene.collection.objects.link(cam)
    scene.camera = cam

    for light in bpy.data.lights:  # USD intensities arrive scaled far past Blender's sun strengths
        if light.type == "SUN":
            light.energy = 5.0
    has_light = any(ob.type == "LIGHT" for ob in bpy.data.objects)
    if not has_light and job.get("sun"):
        sun_data = bpy.data.lights.new("ruinkit-sun", "SUN")
        sun_data.energy = 2.0
        sun = bpy.data.objects.new("ruinkit-sun", sun_data)
        d = Vector(job["sun"]).normalized()
        sun.rotation_mode = "QUATERNION"
        sun.rotation_quaternion = Vector((0, 0, -1)).rotation_difference(d)
        scene.collection.objects.link(sun)

    engine = job["engine"]
    if engine == "cycles":
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = max(1, int(job.get("samples") or 16))
        scene.cycles.use_denoising = False
    elif engine == "eevee":
        scene.render.engine = "BLENDER_EEVEE"
    else:
        scene.render.engine = "BLENDER_WORKBENCH"
        shading = scene.display.shading
        shading.light = "STUDIO"
        shading.color_type = "MATERIAL"
        shading.show_shadows = True
        shading.show_cavity = False
        shading.background_type = "WORLD"
        scene.display.render_aa = "8" if (job.get("samples") or 4) >= 4 else "OFF"
    for tc, out in zip(job["frames"], job["outputs"]):
        whole = int(math.floor(tc))
        scene.frame_set(whole, subframe=tc - whole)
        scene.render.filepath = out
        bpy.ops.render.render(write_still=True)


if __name__ == "__main__":
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    main(args[0])
