"""glTF as it is exported: Draco, quantised and sparse accessors, texCoord sets, texture
transforms, COLOR_0, image formats, required extensions. Each case is a small file with a known
answer: real Khronos samples (../shared/meshes/wild) or a tiny GLB written here."""

from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from conftest import SHARED_MESHES
from gimdiff_cli.convert.albedo import sample_albedo
from gimdiff_cli.convert.load import load_mesh
from gimdiff_cli.convert.source import linear_to_srgb
from gimdiff_cli.convert.pipeline import convert_mesh
from gimdiff_cli.errors import InputError

WILD = SHARED_MESHES / "wild"
# The real files live in ../shared, which a bare clone lacks: those tests skip there, as test_convert's do.
needs_shared = pytest.mark.skipif(not WILD.is_dir(), reason="shared meshes absent")
FLOAT, UBYTE, SHORT, USHORT, UINT = 5126, 5121, 5122, 5123, 5125
# A 64 x 64 texture in four solid quadrants; glTF's UV (u right, v down) addresses it as an image.
QUADRANTS = {"top_left": (220, 30, 30), "top_right": (30, 200, 40), "bottom_left": (40, 50, 210),
             "bottom_right": (230, 220, 20)}
QUAD_POSITIONS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
QUAD_INDICES = np.array([0, 1, 2, 0, 2, 3], np.uint16)
# UVs inside [0.1, 0.9]: a quadrant selected by scale 0.5 is sampled 3 texels from its edges.
QUAD_UV = np.array([[0.1, 0.9], [0.9, 0.9], [0.9, 0.1], [0.1, 0.1]], np.float32)


def quadrant_png() -> bytes:
    img = np.zeros((64, 64, 3), np.uint8)
    img[:32, :32], img[:32, 32:] = QUADRANTS["top_left"], QUADRANTS["top_right"]
    img[32:, :32], img[32:, 32:] = QUADRANTS["bottom_left"], QUADRANTS["bottom_right"]
    return encode(img, "PNG")


def encode(img: np.ndarray, fmt: str) -> bytes:
    out = io.BytesIO()
    Image.fromarray(img).save(out, format=fmt, **({"quality": 95} if fmt == "JPEG" else {}))
    return out.getvalue()


class Glb:
    """A GLB written from arrays: one buffer, one bufferView per array, accessors over them."""

    def __init__(self):
        self.bin = bytearray()
        self.doc = {"asset": {"version": "2.0"}, "buffers": [{}], "bufferViews": [], "accessors": [],
                    "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}]}

    def view(self, data: bytes) -> int:
        self.bin += b"\0" * (-len(self.bin) % 4)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)})
        self.bin += data
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, array, component: int, normalized: bool = False, sparse: dict | None = None,
                 stored: bool = True) -> int:
        dtype = {FLOAT: np.float32, UBYTE: np.uint8, SHORT: np.int16, USHORT: np.uint16, UINT: np.uint32}[component]
        array = np.asarray(array, dtype)
        width = 1 if array.ndim == 1 else array.shape[1]
        acc = {"componentType": component, "count": len(array), "type": ["SCALAR", "VEC2", "VEC3", "VEC4"][width - 1]}
        if stored:
            acc["bufferView"] = self.view(array.tobytes())
        if normalized:
            acc["normalized"] = True
        if sparse is not None:  # {vertex index: value}
            idx = np.array(list(sparse), np.uint32)
            vals = np.asarray(list(sparse.values()), dtype)
            acc["sparse"] = {"count": len(idx), "indices": {"bufferView": self.view(idx.tobytes()), "componentType": UINT},
                             "values": {"bufferView": self.view(vals.tobytes())}}
        if width == 3 and component == FLOAT:
            acc["min"], acc["max"] = array.min(0).tolist(), array.max(0).tolist()
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def image(self, data: bytes, mime: str, webp_extension: bool = False) -> int:
        self.doc.setdefault("images", []).append({"bufferView": self.view(data), "mimeType": mime})
        source = len(self.doc["images"]) - 1
        tex = {"extensions": {"EXT_texture_webp": {"source": source}}} if webp_extension else {"source": source}
        self.doc.setdefault("textures", []).append(tex)
        return len(self.doc["textures"]) - 1

    def write(self, path):
        self.doc["buffers"][0]["byteLength"] = len(self.bin)
        js = json.dumps(self.doc).encode()
        js += b" " * (-len(js) % 4)
        self.bin += b"\0" * (-len(self.bin) % 4)
        body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(self.bin), 0x004E4942) + self.bin
        path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
        return path


def textured_quad(uv=QUAD_UV, factor=(1, 1, 1, 1), texture: bytes | None = None, mime="image/png",
                  texinfo: dict | None = None, extra_attributes: dict | None = None, positions=None, **acc) -> Glb:
    """A unit quad facing +Z; TEXCOORD_0 = `uv`; material with `factor` and (if given) the texture."""
    g = Glb()
    attrs = {"POSITION": g.accessor(QUAD_POSITIONS if positions is None else positions, FLOAT, **acc)}
    if uv is not None:
        attrs["TEXCOORD_0"] = g.accessor(uv, FLOAT)
    for name, (array, component, normalized) in (extra_attributes or {}).items():
        attrs[name] = g.accessor(array, component, normalized)
    pbr = {"baseColorFactor": list(factor)}
    if texture is not None:
        pbr["baseColorTexture"] = {"index": g.image(texture, mime, webp_extension=(mime == "webp-ext")), **(texinfo or {})}
    g.doc["materials"] = [{"pbrMetallicRoughness": pbr}]
    g.doc["meshes"] = [{"primitives": [{"attributes": attrs, "indices": g.accessor(QUAD_INDICES, USHORT), "material": 0}]}]
    return g


def albedo_of(path) -> np.ndarray:
    gim = convert_mesh(path, resolution=64).gim
    return gim.albedo[gim.mask].astype(int)


def assert_colour(albedo: np.ndarray, rgb, tol: int = 1):
    assert len(albedo) > 500
    err = np.abs(albedo - np.asarray(rgb)).max()
    assert err <= tol, f"albedo {np.unique(albedo, axis=0)[:4].tolist()}..., want {rgb}"


def srgb8(linear) -> np.ndarray:
    return np.round(linear_to_srgb(np.asarray(linear, float)) * 255).astype(int)


def source_positions(gim) -> np.ndarray:
    """The GIM's valid positions back in the source file's units."""
    norm = gim.meta["normalization"]
    return gim.xyz[gim.mask] / norm["scale"] + np.asarray(norm["center"])


# --- real files: Draco and vertex colours -----------------------------------------------------

@needs_shared
def test_draco_box_decodes_positions_indices_and_takes_the_factor_alone():
    res = convert_mesh(WILD / "Box-draco" / "Box.gltf", resolution=64)
    assert res.report["faces"] == 12 and res.report["charts"] == 6
    # The source is the cube [-0.5, 0.5]^3 (Draco-quantised), base colour factor (0.8, 0, 0).
    mesh = load_mesh(WILD / "Box-draco" / "Box.gltf")
    assert np.abs(np.abs(mesh.corners) - 0.5).max() < 1e-3
    area = np.linalg.norm(np.cross(mesh.corners[:, 1] - mesh.corners[:, 0], mesh.corners[:, 2] - mesh.corners[:, 0]), axis=1).sum() / 2
    assert area == pytest.approx(6.0, rel=1e-3)
    assert_colour(res.gim.albedo[res.gim.mask].astype(int), srgb8([0.8, 0, 0]), tol=0)


@needs_shared
def test_draco_truck_matches_the_uncompressed_truck():
    draco = load_mesh(WILD / "CesiumMilkTruck-draco" / "CesiumMilkTruck.gltf")
    plain = load_mesh(SHARED_MESHES / "CesiumMilkTruck.glb")
    assert draco.num_faces == plain.num_faces == 3624
    # Every Draco face is an uncompressed face: same corners to the quantisation step, in the same
    # winding (Draco may start a face at another corner), with the same UVs.
    _, match = cKDTree(plain.corners.mean(1)).query(draco.corners.mean(1))
    assert len(np.unique(match)) == plain.num_faces
    turns = [np.roll(plain.corners[match], r, axis=1) for r in range(3)]
    turn = np.argmin([np.abs(t - draco.corners).max(axis=(1, 2)) for t in turns], axis=0)
    rows = np.arange(draco.num_faces)[:, None]
    order = (np.arange(3)[None] - turn[:, None]) % 3  # np.roll by r takes corner (k - r) to k
    assert np.abs(plain.corners[match][rows, order] - draco.corners).max() < 2e-3
    assert np.abs(plain.uv[match][rows, order] - draco.uv).max() < 2e-3
    third = np.full((draco.num_faces, 3), 1 / 3)
    a = sample_albedo(draco, np.arange(draco.num_faces), third).astype(int)
    b = sample_albedo(plain, match, third).astype(int)
    assert np.abs(a - b).mean() < 3.0  # Draco's UV step is up to 4 texels of the 2048 px texture


@needs_shared
@pytest.mark.parametrize("name", ["BoxTextured.glb", "CesiumMilkTruck.glb", "NegativeScaleTest.glb"])
def test_reader_agrees_with_trimesh_on_plain_gltf(name):
    # Same faces in the same order (node tree, TRS, mirrored nodes), same UVs, same textures.
    from gimdiff_cli.convert.gltf import read_gltf
    from gimdiff_cli.convert.load import _read_trimesh

    ours, our_materials, _ = read_gltf(SHARED_MESHES / name)
    theirs, their_materials = _read_trimesh(SHARED_MESHES / name)
    for field in ("corners", "uv"):
        a, b = (np.concatenate([getattr(p, field) for p in parts]) for parts in (ours, theirs))
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert [p.material for p in ours] == [p.material for p in theirs]
    for a, b in zip(our_materials, their_materials, strict=True):
        # trimesh rounds factors to 1/255; ours are the file's
        assert (a.texture is None) == (b.texture is None) and np.allclose(a.factor, b.factor, atol=1 / 255)
        assert a.texture is None or np.array_equal(a.texture, b.texture)


@needs_shared
def test_vertex_colours_without_uvs_are_unwrapped_and_baked():
    # BoxVertexColors: the unit cube [0, 1]^3 whose COLOR_0 equals the position (linear RGB), no
    # material, no UVs: xatlas charts, and each pixel's colour is its own position.
    res = convert_mesh(WILD / "BoxVertexColors.glb", resolution=64)
    assert res.report["charts_xatlas"] == res.report["charts"] > 0
    gim = res.gim
    want = srgb8(np.clip(source_positions(gim), 0, 1))
    assert np.abs(gim.albedo[gim.mask].astype(int) - want).max() <= 1


def test_ply_vertex_colours_are_baked(tmp_path):
    # Two separate quads without UVs, one red and one blue (sRGB uint8 vertex colours).
    v = np.concatenate([QUAD_POSITIONS, QUAD_POSITIONS + [2, 0, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    colors = np.repeat([[255, 0, 0, 255], [0, 0, 255, 255]], 4, axis=0).astype(np.uint8)
    path = tmp_path / "scan.ply"
    trimesh.Trimesh(v, f, vertex_colors=colors, process=False).export(path)
    gim = convert_mesh(path, resolution=64).gim
    left = source_positions(gim)[:, 0] < 1.5
    albedo = gim.albedo[gim.mask].astype(int)
    assert left.any() and (~left).any()
    assert (albedo[left] == [255, 0, 0]).all() and (albedo[~left] == [0, 0, 255]).all()


# --- base colour: factor, texture, texCoord, transforms, COLOR_0 ------------------------------

def test_base_colour_factor_alone(tmp_path):
    path = textured_quad(factor=(0.2, 0.5, 1.0, 1.0)).write(tmp_path / "f.glb")
    assert_colour(albedo_of(path), srgb8([0.2, 0.5, 1.0]), tol=0)


@pytest.mark.parametrize("transform, quadrant", [
    ({"offset": [0.5, 0.0], "scale": [0.5, 0.5]}, "top_right"),
    # u' = 0.5 v, v' = 1 - 0.5 u: rotation by 90 degrees lands in the bottom-left quadrant
    ({"offset": [0.0, 1.0], "rotation": np.pi / 2, "scale": [0.5, 0.5]}, "bottom_left"),
])
def test_texture_transform_selects_one_quadrant(tmp_path, transform, quadrant):
    info = {"extensions": {"KHR_texture_transform": transform}}
    path = textured_quad(uv=QUAD_UV, texture=quadrant_png(), texinfo=info).write(tmp_path / "t.glb")
    assert_colour(albedo_of(path), QUADRANTS[quadrant])


def test_texcoord_index_picks_the_uv_set(tmp_path):
    right = QUAD_UV * 0.5 + [0.5, 0.5]  # bottom-right quadrant
    garbage = QUAD_UV * 0.5  # top-left quadrant
    g = textured_quad(uv=garbage, texture=quadrant_png(), texinfo={"texCoord": 1},
                      extra_attributes={"TEXCOORD_1": (right, FLOAT, False)})
    assert_colour(albedo_of(g.write(tmp_path / "t1.glb")), QUADRANTS["bottom_right"])
    # KHR_texture_transform's texCoord overrides the textureInfo's, and its transform applies.
    info = {"texCoord": 0, "extensions": {"KHR_texture_transform": {"texCoord": 1, "offset": [0.5, 0], "scale": [0.5, 0.5]}}}
    g = textured_quad(uv=garbage, texture=quadrant_png(), texinfo=info,
                      extra_attributes={"TEXCOORD_1": (QUAD_UV, FLOAT, False)})
    assert_colour(albedo_of(g.write(tmp_path / "t2.glb")), QUADRANTS["top_right"])


@pytest.mark.parametrize("factor, want", [((1, 1, 1, 1), (255, 0, 0)), ((0, 1, 1, 1), (0, 0, 0)),
                                          ((1, 1, 0.5, 1), (255, 0, 0))])
def test_color_0_multiplies_texture_and_factor(tmp_path, factor, want):
    white = encode(np.full((8, 8, 3), 255, np.uint8), "PNG")
    red = np.tile(np.array([[255, 0, 0, 255]], np.uint8), (4, 1))  # normalized UNSIGNED_BYTE VEC4
    g = textured_quad(texture=white, factor=factor, extra_attributes={"COLOR_0": (red, UBYTE, True)})
    assert_colour(albedo_of(g.write(tmp_path / "c.glb")), want, tol=0)


def test_color_0_times_a_texture_quadrant(tmp_path):
    grey = np.full((4, 3), 0.5, np.float32)  # linear 0.5 halves each linear channel
    g = textured_quad(uv=QUAD_UV * 0.5, texture=quadrant_png(), extra_attributes={"COLOR_0": (grey, FLOAT, False)})
    from gimdiff_cli.convert.source import srgb_to_linear
    want = srgb8(0.5 * srgb_to_linear(np.array(QUADRANTS["top_left"]) / 255))
    assert_colour(albedo_of(g.write(tmp_path / "g.glb")), want)


@pytest.mark.parametrize("fmt, mime, tol", [("PNG", "image/png", 0), ("JPEG", "image/jpeg", 3),
                                            ("WEBP", "image/webp", 3), ("WEBP", "webp-ext", 3)])
def test_png_jpeg_and_webp_images(tmp_path, fmt, mime, tol):
    colour = (200, 100, 50)
    data = encode(np.full((16, 16, 3), colour, np.uint8), fmt)
    g = textured_quad(texture=data, mime=mime)
    if mime == "webp-ext":
        g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = ["EXT_texture_webp"]
    assert_colour(albedo_of(g.write(tmp_path / "img.glb")), colour, tol=tol)


# --- accessors: sparse, quantised --------------------------------------------------------------

def test_sparse_accessors_displace_a_vertex_and_fill_a_bufferless_one(tmp_path):
    g = textured_quad(sparse={2: [1.0, 3.0, 0.0]})  # corner (1, 1, 0) moves to (1, 3, 0)
    # COLOR_0 with no bufferView (zeros) whose sparse values make every vertex green
    green = g.accessor(np.zeros((4, 3)), FLOAT, stored=False, sparse={i: [0, 1, 0] for i in range(4)})
    g.doc["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"] = green
    gim = convert_mesh(g.write(tmp_path / "s.glb"), resolution=64).gim
    assert gim.meta["normalization"]["center"] == pytest.approx([0.5, 1.5, 0.0], abs=1e-6)
    assert gim.meta["normalization"]["scale"] == pytest.approx(1 / 3)
    assert source_positions(gim)[:, 1].max() == pytest.approx(3.0, abs=0.05)
    assert_colour(gim.albedo[gim.mask].astype(int), (0, 255, 0), tol=0)


def test_quantised_positions_and_uvs(tmp_path):
    # KHR_mesh_quantization: normalized SHORT positions (32767 = 1) under a node scale of 2,
    # normalized UNSIGNED_SHORT UVs into the top-right quadrant.
    g = Glb()
    pos = g.accessor((QUAD_POSITIONS * 32767).astype(np.int16), SHORT, normalized=True)
    uv = g.accessor(np.round((QUAD_UV * 0.5 + [0.5, 0]) * 65535).astype(np.uint16), USHORT, normalized=True)
    g.doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": g.image(quadrant_png(), "image/png")}}}]
    g.doc["meshes"] = [{"primitives": [{"attributes": {"POSITION": pos, "TEXCOORD_0": uv},
                                        "indices": g.accessor(QUAD_INDICES, USHORT), "material": 0}]}]
    g.doc["nodes"] = [{"mesh": 0, "scale": [2, 2, 2]}]
    g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = ["KHR_mesh_quantization"]
    gim = convert_mesh(g.write(tmp_path / "q.glb"), resolution=64).gim
    assert gim.meta["normalization"]["center"] == pytest.approx([1, 1, 0], abs=1e-6)
    assert gim.meta["normalization"]["scale"] == pytest.approx(0.5)
    assert_colour(gim.albedo[gim.mask].astype(int), QUADRANTS["top_right"])


# --- unsupported required extensions ------------------------------------------------------------

@pytest.mark.parametrize("extension", ["KHR_texture_basisu", "EXT_meshopt_compression"])
def test_unsupported_required_extension_is_one_line(tmp_path, extension):
    g = textured_quad()
    g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = [extension]
    path = g.write(tmp_path / "ktx.glb")
    with pytest.raises(InputError, match=f"{path}: requires the glTF extension {extension}"):
        convert_mesh(path, resolution=64)


def test_unsupported_required_extension_through_the_cli(tmp_path):
    from click.testing import CliRunner

    from gimdiff_cli.cli import main

    g = textured_quad()
    g.doc["extensionsUsed"] = g.doc["extensionsRequired"] = ["KHR_texture_basisu"]
    path = g.write(tmp_path / "ktx.glb")
    result = CliRunner().invoke(main, ["convert", str(path), "-o", str(tmp_path / "out.npz")])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "KHR_texture_basisu" in lines[0] and str(path) in lines[0]
    assert "Traceback" not in result.output and not (tmp_path / "out.npz").exists()


def test_missing_image_warns_and_uses_the_factor(tmp_path):
    g = textured_quad(factor=(0.2, 0.5, 1.0, 1.0), texture=quadrant_png())
    g.doc["images"] = [{"uri": "missing.png"}]
    res = convert_mesh(g.write(tmp_path / "m.glb"), resolution=64)
    assert any("missing.png is missing" in w for w in res.report["warnings"])
    assert_colour(res.gim.albedo[res.gim.mask].astype(int), srgb8([0.2, 0.5, 1.0]), tol=0)
