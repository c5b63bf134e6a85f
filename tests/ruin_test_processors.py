"""Processors defined by the tests themselves, to test the core without the real ones."""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Vt

from ruinkit import Param, Processor
from ruinkit.processor import Vec3


def _lift_task(task):
    """Per-building work of Lift: plain data in, plain data out (runs in workers with --jobs)."""
    path, seed, height = task
    rng = np.random.default_rng(seed)
    return path, float(height * (0.5 + rng.random()))


class Lift(Processor):
    """Raises every building over the years (a stand-in for collapse)."""

    name = "lift"
    version = "1.2"
    params = (
        Param("height", float, 1.0, "Height reached at the last year.", min=0, max=100,
              schema_attr="ruin:test:height"),
        Param("mode", str, "linear", "How it rises.", choices=("linear", "step")),
        Param("offset", Vec3, Vec3((0.0, 0.0, 0.0)), "Added to every lift."),
        Param("enabled", bool, True, "Whether anything happens."),
    )

    def run(self, ctx):
        tasks = [(b.path, ctx.seed_for(b.path), ctx.param_for(ctx.stage.GetPrimAtPath(b.path), "height"))
                 for b in ctx.scene.buildings]
        task = ctx.progress.task("lifting", total=len(tasks))
        results = [r for r in ctx.map(_lift_task, tasks, keys=[t[0] for t in tasks]) if r is not None]
        task.advance(len(results))
        task.close()
        if not ctx.params["enabled"]:
            return
        off = ctx.params["offset"]
        with Sdf.ChangeBlock():
            for path, h in results:
                spec = Sdf.CreatePrimInLayer(ctx.layer, path)
                attr = Sdf.AttributeSpec(spec, "xformOp:translate:lift", Sdf.ValueTypeNames.Double3)
                ctx.layer.SetTimeSample(attr.path, ctx.timeline.start, (off[0], off[1], off[2]))
                ctx.layer.SetTimeSample(attr.path, ctx.timeline.end, (off[0], off[1], off[2] + h))
                order = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray,
                                          Sdf.VariabilityUniform)
                order.default = ["xformOp:translate:lift"]

    def describe(self, ctx):
        return [f"lift {b.path}" for b in ctx.scene.buildings]


class Paint(Processor):
    """Reads what Lift wrote and paints the lifted buildings (a stand-in for moss)."""

    name = "paint"
    version = "1"
    requires = ("lift",)
    params = (Param("color", Vec3, Vec3((0.2, 0.4, 0.1)), "Paint colour."),)

    def run(self, ctx):
        for b in ctx.scene.buildings:
            prim = ctx.stage.GetPrimAtPath(b.path)
            lifted = prim.GetAttribute("xformOp:translate:lift").GetNumTimeSamples()
            spec = Sdf.CreatePrimInLayer(ctx.layer, b.path)
            attr = Sdf.AttributeSpec(spec, "ruin:test:sawLift", Sdf.ValueTypeNames.Int)
            attr.default = int(lifted)
        swatch = ctx.output_dir / "paint_textures" / "swatch.txt"  # a side file, like a baked texture
        swatch.parent.mkdir(parents=True, exist_ok=True)
        swatch.write_text(repr(tuple(ctx.params["color"])))
        spec = Sdf.CreatePrimInLayer(ctx.layer, "/World")
        asset = Sdf.AttributeSpec(spec, "ruin:test:swatch", Sdf.ValueTypeNames.Asset)
        asset.default = Sdf.AssetPath("./paint_textures/swatch.txt")
        phys = ctx.sublayer("physics")
        scene = Sdf.CreatePrimInLayer(phys, "/PhysicsScene")
        scene.specifier = Sdf.SpecifierDef
        scene.typeName = "PhysicsScene"


class Boom(Processor):
    """Always fails: checks that a failed run leaves earlier outputs intact."""

    name = "boom"
    version = "0"
    after = ("lift", "paint")

    def run(self, ctx):
        Sdf.CreatePrimInLayer(ctx.layer, "/Half/Written")
        raise RuntimeError("kaboom")


ALL = {"lift": Lift, "paint": Paint}


def _poison_task(task):
    """Per-building work of Poison: raises for the poisoned buildings, every time."""
    path, poisoned = task
    if path in poisoned:
        raise ValueError(f"{path} is poisoned")
    return path


class Poison(Processor):
    """Marks every building it visits; its tasks for the ``paths`` buildings always fail."""

    name = "poison"
    version = "1"
    after = ("fracture", "lift")
    params = (Param("paths", list, [], "Buildings whose task raises."),)

    def run(self, ctx):
        tasks = [(b.path, tuple(ctx.params["paths"])) for b in ctx.scene.buildings]
        results = ctx.map(_poison_task, tasks, keys=[t[0] for t in tasks])
        with Sdf.ChangeBlock():
            for path in results:
                if path is None:  # its block was given up: leave it alone
                    continue
                spec = Sdf.CreatePrimInLayer(ctx.layer, path)
                Sdf.AttributeSpec(spec, "ruin:test:visited", Sdf.ValueTypeNames.Bool).default = True


class PoisonBlock(Poison):
    """Poison that runs per block on the workers (scope "block")."""

    name = "poisonblock"
    scope = "block"


def _die_once_task(task):
    """Per-building work of DieOnce: the first worker to run the ``victim`` building kills
    itself (SIGKILL, as the OOM killer would); every later run of it works."""
    import os
    import signal

    path, victim, marker = task
    if path == victim and not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return path


class DieOnce(Processor):
    """Marks every building; the process that first runs ``victim`` dies mid-task."""

    name = "dieonce"
    version = "1"
    params = (Param("victim", str, "", "Building whose first run kills its worker."),
              Param("marker", str, "", "File that records the death."))

    def run(self, ctx):
        tasks = [(b.path, ctx.params["victim"], ctx.params["marker"]) for b in ctx.scene.buildings]
        with Sdf.ChangeBlock():
            for path in ctx.map(_die_once_task, tasks, keys=[t[0] for t in tasks]):
                if path is not None:
                    spec = Sdf.CreatePrimInLayer(ctx.layer, path)
                    Sdf.AttributeSpec(spec, "ruin:test:visited", Sdf.ValueTypeNames.Bool).default = True


class Wreck(Processor):
    """Makes what real processors make, per building, to test the core's output structure:
    new prims under each building (a moving piece bound to a material of the building's own,
    joints in a physics sublayer), a part hidden (``active = false``, which the base never
    authors), an override of a value the base authors (the roof's points), a relationship
    that leaves the building (to a site prim), and a site-level prim."""

    name = "wreck"
    version = "1"
    params = (Param("drop", float, 1.0, "How far the piece falls.", min=0, max=100),)

    def run(self, ctx):
        layer, t0, t1 = ctx.layer, ctx.timeline.start, ctx.timeline.end
        phys = ctx.sublayer("physics")
        with Sdf.ChangeBlock():
            for i, b in enumerate(ctx.scene.buildings):
                mat = Sdf.CreatePrimInLayer(layer, f"{b.path}/RuinMaterials/Dust")
                mat.specifier, mat.typeName = Sdf.SpecifierDef, "Material"
                Sdf.CreatePrimInLayer(layer, f"{b.path}/RuinMaterials").specifier = Sdf.SpecifierDef
                debris = Sdf.CreatePrimInLayer(layer, f"{b.path}/Debris")
                debris.specifier, debris.typeName = Sdf.SpecifierDef, "Xform"
                piece = Sdf.PrimSpec(debris, "Piece", Sdf.SpecifierDef, "Mesh")
                pts = Sdf.AttributeSpec(piece, "points", Sdf.ValueTypeNames.Point3fArray)
                for k, t in enumerate((t0, (t0 + t1) / 2, t1)):
                    z = 3.0 - ctx.params["drop"] * k / 2 - 0.1 * i
                    layer.SetTimeSample(pts.path, t, Vt.Vec3fArray([(0, 0, z), (1, 0, z), (1, 1, z)]))
                Sdf.AttributeSpec(piece, "faceVertexCounts", Sdf.ValueTypeNames.IntArray).default = [3]
                Sdf.AttributeSpec(piece, "faceVertexIndices", Sdf.ValueTypeNames.IntArray).default = [0, 1, 2]
                color = Sdf.AttributeSpec(piece, "primvars:displayColor", Sdf.ValueTypeNames.Color3fArray)
                layer.SetTimeSample(color.path, t0, Vt.Vec3fArray([(0.5, 0.5, 0.5)]))  # never changes: folded
                layer.SetTimeSample(color.path, t1, Vt.Vec3fArray([(0.5, 0.5, 0.5)]))
                rel = Sdf.RelationshipSpec(piece, "material:binding")
                rel.targetPathList.Prepend(Sdf.Path(f"{b.path}/RuinMaterials/Dust"))
                piece.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["MaterialBindingAPI"]))
                leak = Sdf.RelationshipSpec(debris, "ruin:test:site")
                leak.targetPathList.Prepend(Sdf.Path("/World/Bench"))
                door = Sdf.CreatePrimInLayer(layer, f"{b.path}/Door")
                door.SetInfo("active", False)
                roof = Sdf.CreatePrimInLayer(layer, f"{b.path}/Roof")
                roof_pts = Sdf.AttributeSpec(roof, "points", Sdf.ValueTypeNames.Point3fArray)
                base_pts = ctx.stage.GetPrimAtPath(f"{b.path}/Roof").GetAttribute("points").Get()
                roof_pts.default = [(p[0], p[1], p[2] - 0.5) for p in base_pts]
                wall = ctx.stage.GetPrimAtPath(f"{b.path}/Wall_South")
                if wall.GetAttribute("xformOpOrder").HasAuthoredValue():  # the fall of a part with ops
                    spec = Sdf.CreatePrimInLayer(layer, wall.GetPath())
                    op = Sdf.AttributeSpec(spec, "xformOp:translate:wreck", Sdf.ValueTypeNames.Double3)
                    layer.SetTimeSample(op.path, t0, (0.0, 0.0, 0.0))
                    layer.SetTimeSample(op.path, t1, (0.0, 0.0, -1.0))
                    order = list(wall.GetAttribute("xformOpOrder").Get()) + ["xformOp:translate:wreck"]
                    Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray,
                                      Sdf.VariabilityUniform).default = order
                joint = Sdf.CreatePrimInLayer(phys, f"{b.path}/Debris/Joints/J0")
                joint.specifier, joint.typeName = Sdf.SpecifierDef, "PhysicsFixedJoint"
                Sdf.CreatePrimInLayer(phys, f"{b.path}/Debris/Joints").specifier = Sdf.SpecifierDef
                body = Sdf.RelationshipSpec(joint, "physics:body0")
                body.targetPathList.Prepend(Sdf.Path(f"{b.path}/Debris/Piece"))
            site = Sdf.CreatePrimInLayer(layer, "/World/RuinVegetation")
            site.specifier, site.typeName = Sdf.SpecifierDef, "Xform"


class Look(Processor):
    """Reads the standing geometry through the core and writes how many pieces it saw (a
    stand-in for ivy, moss and trees, which share that read)."""

    name = "look"
    version = "1"

    def run(self, ctx):
        from ruinkit import standing

        seen = standing.of(ctx)
        spec = Sdf.CreatePrimInLayer(ctx.layer, "/World")
        attr = Sdf.AttributeSpec(spec, f"ruin:test:{self.name}Pieces", Sdf.ValueTypeNames.Int)
        attr.default = len(seen.paths)


class LookAgain(Look):
    name = "lookagain"
    after = ("look",)


READERS = {"look": Look, "lookagain": LookAgain}


class NotANumber(Processor):
    """Writes a quaternion with a NaN in one time sample (a stand-in for a processor bug):
    the pipeline must refuse to write anything."""

    name = "nan"
    version = "1"

    def run(self, ctx):
        spec = Sdf.CreatePrimInLayer(ctx.layer, "/World")
        attr = Sdf.AttributeSpec(spec, "ruin:test:turn", Sdf.ValueTypeNames.Quatf)
        ctx.layer.SetTimeSample(attr.path, 0.0, Gf.Quatf(1, 0, 0, 0))
        ctx.layer.SetTimeSample(attr.path, 12.0, Gf.Quatf(1, 0, float("nan"), 0))
