"""Import a GLB or OBJ in Blender (headless) and print what it holds; run by tests/test_blender.py:
    blender -b --python tests/blender/import_check.py -- FILE
Debian's Blender 3.4 glTF importer still uses numpy.bool, gone since numpy 1.24: aliased here."""
import sys
import numpy
if not hasattr(numpy, "bool"):
    numpy.bool = bool
import bpy
path = sys.argv[sys.argv.index("--") + 1]
bpy.ops.wm.read_factory_settings(use_empty=True)
if path.endswith(".glb"):
    bpy.ops.import_scene.gltf(filepath=path)
else:
    try:
        bpy.ops.wm.obj_import(filepath=path)
    except AttributeError:
        bpy.ops.import_scene.obj(filepath=path)
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
images = [i.name for i in bpy.data.images]
faces = sum(len(o.data.polygons) for o in meshes)
uv = all(len(o.data.uv_layers) > 0 for o in meshes)
tex = []
for m in bpy.data.materials:
    if m.use_nodes:
        tex += [n.image.name for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image]
print("RESULT", path, "objects", len(meshes), sorted(o.name for o in meshes), "faces", faces, "uv", uv, "textures", tex, "images", images)
