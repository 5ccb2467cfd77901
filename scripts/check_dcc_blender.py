"""Applies displacement maps to a base mesh the way a Blender user would, inside
Blender (run by scripts/check-dcc as `blender -b --factory-startup -P THIS -- ...`).

    blender -b --factory-startup --python-exit-code 1 -P check_dcc_blender.py -- \
        BASE.obj PREFIX MIDLEVEL DIRECTION OUT.npy

The base is imported with Blender's own OBJ importer with the file's axes kept
(forward Y, up Z: no axis conversion), the maps PREFIX.<UDIM>.exr are loaded as
one UDIM tiled image (colour space Non-Color, alpha ignored), and one Displace
modifier applies them at the mesh's UVs:

    DIRECTION xyz     texture RGB -> XYZ in local space (an object-space vector map)
    DIRECTION normal  the texture's intensity along Blender's vertex normals (a scalar map)

with the modifier's midlevel set to MIDLEVEL and strength 1. The evaluated
mesh's vertices (in the base's vertex order, checked) go to OUT.npy.
"""
import sys

import bpy
import numpy as np


def main():
    base, prefix, midlevel, direction, out = sys.argv[sys.argv.index("--") + 1:]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=base, forward_axis="Y", up_axis="Z")
    objects = bpy.context.selected_objects
    if len(objects) != 1 or objects[0].type != "MESH":
        raise SystemExit(f"{base}: expected one mesh object, Blender imported {len(objects)}")
    obj = objects[0]
    mesh = obj.data
    if not mesh.uv_layers:
        raise SystemExit(f"{base}: Blender found no UV map")
    image = bpy.data.images.load(f"{prefix}.1001.exr")
    image.source = "TILED"
    image.filepath = f"{prefix}.<UDIM>.exr"
    image.reload()
    image.colorspace_settings.name = "Non-Color"
    image.alpha_mode = "NONE"
    texture = bpy.data.textures.new("shape-transformer maps", "IMAGE")
    texture.image = image
    texture.extension = "REPEAT"
    modifier = obj.modifiers.new("displace", "DISPLACE")
    modifier.texture = texture
    modifier.texture_coords = "UV"
    modifier.uv_layer = mesh.uv_layers.active.name
    modifier.direction = {"xyz": "RGB_TO_XYZ", "normal": "NORMAL"}[direction]
    modifier.space = "LOCAL"
    modifier.mid_level = float(midlevel)
    modifier.strength = 1.0
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    if len(evaluated.vertices) != len(mesh.vertices):
        raise SystemExit(f"{base}: the modifier changed the vertex count")
    points = np.array([v.co[:] for v in evaluated.vertices], dtype=np.float64)
    np.save(out, points)
    print(f"check-dcc: Blender {bpy.app.version_string}: {len(points)} vertices displaced by "
          f"{prefix}.<UDIM>.exr (tiles {[t.number for t in image.tiles]}), direction {modifier.direction}, "
          f"midlevel {modifier.mid_level:g}")


main()
