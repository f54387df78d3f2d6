"""No internal error from bad data, ever (issue 15, item 3): seeded mutations of real files.

Each case copies a small real mesh (GLB, multi-file glTF, Draco glTF, OBJ + MTL + texture, binary
and ASCII PLY) into a folder, damages it in one way (truncation, flipped bytes in the binary data or
the JSON, an edited accessor, bufferView, primitive, node, image or material field, a NaN or an
out-of-range index written into the binary data, a corrupt OBJ or PLY line, header or texture) and
runs `gimdiff convert` in-process through click. The command must end in one of two ways: exit 0
with a loadable GIM, or exit 1 with exactly one line `gimdiff: error: ...` (no traceback, no
`internal error`, no stray Python warning), within a few seconds (a count of 2^31 must not
allocate gigabytes). The default run takes 300 cases of one seed (~30 s here); `-m slow` adds
900 more from three other seeds.

Above the fuzz cases, the loader's rules one by one, on small files written here.
"""

from __future__ import annotations

import functools
import json
import re
import signal
import struct
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import trimesh

from conftest import SHARED_MESHES
from gimdiff_cli.convert.load import load_mesh
from gimdiff_cli.convert.pipeline import convert_mesh
from gimdiff_cli.errors import InputError
from test_convert_gltf import FLOAT, QUAD_POSITIONS, QUAD_UV, quadrant_png, textured_quad

# The fuzz cases mutate real files from ../shared, which a bare clone lacks.
needs_shared = pytest.mark.skipif(not (SHARED_MESHES / "wild").is_dir(), reason="shared meshes absent")

SEED = 153
NUM_CASES = 300
RESOLUTION = 32
CASE_SECONDS = 10.0  # CPU seconds per case; the slowest (spot.obj through xatlas) takes ~2 s here
NON_FINITE = (np.nan, np.inf, -np.inf, 3.0e38, -3.0e38)
# A Python warning raised in gimdiff's code during a case is a stray stderr line of the real CLI,
# and fails the case, except these known ones (file, message) that wait for a fix elsewhere:
# raster.py's closest-point test divides by a zero-length pixel-space edge (0/0; NaN distances).
KNOWN_WARNINGS = {("convert/raster.py", "invalid value encountered in divide"),
                  ("convert/raster.py", "invalid value encountered in minimum")}


@dataclass(frozen=True)
class Bundle:
    """A mesh file and the files beside it (buffers, images, material library): name -> bytes."""

    kind: str  # "glb", "gltf", "obj" or "ply"
    entry: str
    files: dict[str, bytes]

    def replace(self, **files: bytes) -> "Bundle":
        return Bundle(self.kind, self.entry, {**self.files, **files})


# --- the real files ---------------------------------------------------------------------------

def split_glb(data: bytes) -> tuple[dict, bytes]:
    """A well-formed GLB -> (JSON document, BIN chunk)."""
    (json_len,) = struct.unpack_from("<I", data, 12)
    doc = json.loads(data[20:20 + json_len])
    (bin_len,) = struct.unpack_from("<I", data, 20 + json_len)
    return doc, data[28 + json_len:28 + json_len + bin_len]


def join_glb(doc: dict | list, binary: bytes) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def glb_to_gltf(data: bytes, stem: str) -> Bundle:
    """A GLB as a multi-file glTF: the JSON, the buffer as STEM.bin, embedded images as files."""
    doc, binary = split_glb(data)
    doc["buffers"][0]["uri"] = f"{stem}.bin"
    files = {f"{stem}.bin": binary}
    for i, image in enumerate(doc.get("images", [])):
        view = doc["bufferViews"][image.pop("bufferView")]
        ext = "png" if image.pop("mimeType", "image/png") == "image/png" else "jpg"
        files[image.setdefault("uri", f"{stem}_{i}.{ext}")] = binary[view.get("byteOffset", 0):][:view["byteLength"]]
    return Bundle("gltf", f"{stem}.gltf", {f"{stem}.gltf": json.dumps(doc, indent=1).encode(), **files})


def single(path, kind: str = "glb") -> Bundle:
    return Bundle(kind, path.name, {path.name: path.read_bytes()})


def folder(path, kind: str) -> Bundle:
    """A mesh file and everything in its folder (a Draco glTF's .bin, an OBJ's MTL and texture)."""
    return Bundle(kind, path.name, {p.name: p.read_bytes() for p in path.parent.iterdir() if p.is_file()})


def ply_from(path, name: str, encoding: str) -> Bundle:
    """A real mesh written as PLY by trimesh (vertex colours or UVs kept where it has them)."""
    mesh = trimesh.load(path, force="mesh", process=False)
    return Bundle("ply", name, {name: mesh.export(file_type="ply", encoding=encoding)})


@functools.lru_cache(maxsize=1)
def sources() -> dict[str, tuple[Bundle, int]]:
    """name -> (bundle, weight: how many of the cases mutate it, relative)."""
    m = SHARED_MESHES
    return {
        "BoxTextured.glb": (single(m / "BoxTextured.glb"), 6),
        "BoxVertexColors.glb": (single(m / "wild" / "BoxVertexColors.glb"), 4),
        "Fox.glb": (single(m / "Fox.glb"), 4),
        "Avocado.glb": (single(m / "Avocado.glb"), 1),
        "BoxTextured.gltf": (glb_to_gltf((m / "BoxTextured.glb").read_bytes(), "box"), 5),
        "Box-draco.gltf": (folder(m / "wild" / "Box-draco" / "Box.gltf", "gltf"), 3),
        "spot.obj": (folder(m / "spot" / "spot.obj", "obj"), 3),
        "capsule.obj": (folder(m / "capsule" / "capsule.obj", "obj"), 2),
        "BoxVertexColors.ply": (ply_from(m / "wild" / "BoxVertexColors.glb", "colours.ply", "ascii"), 3),
        "Fox.ply": (ply_from(m / "Fox.glb", "fox.ply", "binary"), 3),
    }


# --- mutations ----------------------------------------------------------------------------------
# Each takes the generator and a bundle and returns the damaged bundle and what was done, or None
# where it does not apply (a Draco file has no float accessor in its buffer to poison).

Mutation = Callable[[np.random.Generator, Bundle], "tuple[Bundle, str] | None"]


def pick(rng: np.random.Generator, items):
    return items[int(rng.integers(len(items)))]


def flip(rng: np.random.Generator, data: bytes, start: int = 0, stop: int | None = None, most: int = 16) -> bytes:
    """`data` with 1..`most` random bytes in [start, stop) XORed with random non-zero values."""
    stop = len(data) if stop is None else stop
    out = bytearray(data)
    if stop > start:
        at = rng.integers(start, stop, int(rng.integers(1, most + 1)))
        out_view = np.frombuffer(out, np.uint8)
        out_view[at] ^= rng.integers(1, 256, len(at)).astype(np.uint8)
    return bytes(out)


def truncate(rng, b: Bundle):
    name = b.entry if rng.random() < 0.7 else pick(rng, sorted(b.files))
    cut = int(rng.integers(0, max(len(b.files[name]), 1)))
    return b.replace(**{name: b.files[name][:cut]}), f"{name} cut at byte {cut}"


def flip_bytes(rng, b: Bundle):
    name = b.entry if rng.random() < 0.6 else pick(rng, sorted(b.files))
    data, start = b.files[name], 0
    if b.kind == "glb" and name == b.entry and rng.random() < 0.7:  # mostly the BIN chunk
        start = 28 + struct.unpack_from("<I", data, 12)[0]
    elif b.kind == "ply" and name == b.entry and rng.random() < 0.7:  # mostly the body
        start = data.index(b"end_header") + 11
    return b.replace(**{name: flip(rng, data, start)}), f"bytes flipped in {name} from {start}"


# glTF: the document and its (first) buffer, edited and written back the way the bundle holds them.

def gltf_parts(b: Bundle) -> tuple[dict, bytes]:
    if b.kind == "glb":
        return split_glb(b.files[b.entry])
    doc = json.loads(b.files[b.entry])
    return doc, b.files[doc["buffers"][0]["uri"]]


def gltf_write(b: Bundle, doc, binary: bytes) -> Bundle:
    if b.kind == "glb":
        return b.replace(**{b.entry: join_glb(doc, binary)})
    uri = json.loads(b.files[b.entry])["buffers"][0]["uri"]
    return b.replace(**{b.entry: json.dumps(doc).encode(), uri: binary})


def json_span(b: Bundle) -> tuple[int, int]:
    """Where the JSON text lies in the entry file."""
    if b.kind == "glb":
        return 20, 20 + struct.unpack_from("<I", b.files[b.entry], 12)[0]
    return 0, len(b.files[b.entry])


def flip_json(rng, b: Bundle):
    start, stop = json_span(b)
    return b.replace(**{b.entry: flip(rng, b.files[b.entry], start, stop, most=3)}), "bytes flipped in the JSON"


def digits_json(rng, b: Bundle):
    """Random digits of the JSON changed: mostly still valid JSON, with other numbers."""
    start, stop = json_span(b)
    data = bytearray(b.files[b.entry])
    where = [i for i in range(start, stop) if 48 <= data[i] <= 57]
    for i in rng.choice(where, int(rng.integers(1, 4))):
        data[i] = int(rng.integers(48, 58))
    return b.replace(**{b.entry: bytes(data)}), "digits changed in the JSON"


def glb_header(rng, b: Bundle):
    if b.kind != "glb":
        return None
    data = bytearray(b.files[b.entry])
    json_len = struct.unpack_from("<I", data, 12)[0]
    at = pick(rng, [4, 8, 12, 16, 20 + json_len, 24 + json_len])  # version, length, chunk lengths and types
    struct.pack_into("<I", data, at, pick(rng, [0, 1, 3, 7, len(data) + 1, 2**31, 2**32 - 1, 0x004E4942]))
    return b.replace(**{b.entry: bytes(data)}), f"GLB header word at {at} changed"


def attribute_accessors(doc: dict) -> list[tuple[str, int]]:
    """(attribute name or "indices", accessor index) of every primitive."""
    out = []
    for mesh in doc.get("meshes", []):
        for prim in mesh["primitives"]:
            out += list(prim["attributes"].items()) + ([("indices", prim["indices"])] if "indices" in prim else [])
    return out


def poison_values(rng, b: Bundle):
    """A NaN, an infinity or a huge float written into POSITION / TEXCOORD / COLOR data, or an
    out-of-range index into the indices."""
    doc, binary = gltf_parts(b)
    stored = [(name, i) for name, i in attribute_accessors(doc) if "bufferView" in doc["accessors"][i]
              and name in ("POSITION", "TEXCOORD_0", "COLOR_0", "indices")]
    if not stored:
        return None
    name, index = pick(rng, stored)
    a = doc["accessors"][index]
    view = doc["bufferViews"][a["bufferView"]]
    dtype = {5121: "<u1", 5123: "<u2", 5125: "<u4", 5126: "<f4"}.get(a["componentType"])
    if dtype is None:
        return None
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[a["type"]]
    size = np.dtype(dtype).itemsize
    stride = view.get("byteStride", width * size)
    out = bytearray(binary)
    for _ in range(int(rng.integers(1, 4))):
        at = view.get("byteOffset", 0) + a.get("byteOffset", 0) + int(rng.integers(a["count"])) * stride
        at += int(rng.integers(width)) * size
        value = (pick(rng, [a["count"], 255, 65535, 2**32 - 1]) if name == "indices" else pick(rng, NON_FINITE))
        out[at:at + size] = np.array(value).astype(dtype).tobytes() if name != "indices" else \
            np.array(min(value, np.iinfo(dtype).max), dtype).tobytes()
    return gltf_write(b, doc, bytes(out)), f"{name} (accessor {index}) poisoned"


def _edit_accessor(rng, doc, binary):
    index = int(rng.integers(len(doc["accessors"])))
    a = doc["accessors"][index]
    key = pick(rng, ["count", "byteOffset", "componentType", "type", "bufferView", "normalized", "sparse", None])
    count = a.get("count", 1)
    value = {
        "count": [0, 1, count - 1, count + 1, 2 * count + 7, 2**31, 2**32 + 1, -1, 2.5, "3"],
        "byteOffset": [1, 2, 4, len(binary), 2**31, -4, 0.5],
        "componentType": [5120, 5121, 5122, 5123, 5125, 5126, 5124, 5130, 0, "5126"],
        "type": ["SCALAR", "VEC2", "VEC3", "VEC4", "MAT2", "MAT4", "vec3", 3],
        "bufferView": [len(doc.get("bufferViews", [])), 99, -1, 0, 1, "0"],
        "normalized": [True, "yes"],
        "sparse": [{"count": pick(rng, [1, count, 2**31, 0, -1]),
                    "indices": {"bufferView": 0, "componentType": pick(rng, [5121, 5123, 5125, 5126, 7])},
                    "values": {"bufferView": pick(rng, [0, 1, 99])}}, "x", {"count": 1}],
        None: [None],
    }[key]
    if key is None:
        key = pick(rng, sorted(a))
        del a[key]
        return f"accessor {index} without {key}"
    a[key] = pick(rng, value)
    return f"accessor {index} {key} = {a[key]!r}"[:120]


def _edit_view(rng, doc, binary):
    if not doc.get("bufferViews"):
        return None
    index = int(rng.integers(len(doc["bufferViews"])))
    v = doc["bufferViews"][index]
    key = pick(rng, ["byteLength", "byteOffset", "byteStride", "buffer"])
    length = v.get("byteLength", 0)
    v[key] = pick(rng, {
        "byteLength": [0, 1, length - 1, length + 1, 2**31, -1],
        "byteOffset": [1, len(binary), 2**31, -8],
        "byteStride": [0, 1, 2, 3, 4, 8, 252, 256, 2**31, -4],
        "buffer": [1, 5, -1, "0"],
    }[key])
    return f"bufferView {index} {key} = {v[key]!r}"


def _edit_buffer(rng, doc, binary):
    buf = doc["buffers"][0]
    key, value = pick(rng, [("byteLength", 0), ("byteLength", len(binary) + 1), ("byteLength", 2**40),
                            ("byteLength", -1), ("uri", "missing.bin"), ("uri", "sub/dir.bin"),
                            ("uri", "data:application/octet-stream;base64,@@@"), ("uri", "data:;base64,AAAA"),
                            ("uri", 7)])
    buf[key] = value
    return f"buffer 0 {key} = {value!r}"


def _edit_primitive(rng, doc, binary):
    prim = pick(rng, [p for m in doc["meshes"] for p in m["primitives"]])
    n = len(doc["accessors"])
    position = prim["attributes"].get("POSITION", 0)
    key, value = pick(rng, [
        ("indices", int(rng.integers(-1, n + 2))), ("indices", position), ("indices", "0"),
        ("POSITION", int(rng.integers(-1, n + 2))), ("TEXCOORD_0", int(rng.integers(-1, n + 2))),
        ("COLOR_0", int(rng.integers(-1, n + 2))), ("TEXCOORD_0", position),
        ("mode", int(rng.integers(-1, 8))), ("mode", "4"), ("material", len(doc.get("materials", [])) + 2),
        ("material", -1), ("material", 0.5), ("attributes", {}), ("attributes", "x"),
        ("extensions", {"KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}}),
    ])
    target = prim["attributes"] if key in ("POSITION", "TEXCOORD_0", "COLOR_0") else prim
    target[key] = value
    return f"primitive {key} = {value!r}"


def _edit_node(rng, doc, binary):
    index = int(rng.integers(len(doc["nodes"])))
    node = doc["nodes"][index]
    key, value = pick(rng, [
        ("mesh", len(doc["meshes"])), ("mesh", -1), ("mesh", "0"), ("matrix", [float("nan")] * 16),
        ("matrix", [1.0] * 15), ("matrix", "x"), ("matrix", [1e308] * 16),
        ("matrix", [1e30, 0, 0, 0, 0, 1e30, 0, 0, 0, 0, 1e30, 0, 0, 0, 0, 1]),
        ("translation", [float("nan"), 0, 0]), ("translation", [1e308, 1e308, 1e308]), ("translation", [0, 0]),
        ("rotation", [0, 0, 0, 0]), ("rotation", [float("inf"), 0, 0, 1]), ("rotation", [1, 2]),
        ("scale", [0, 0, 0]), ("scale", [1e30, 1e30, 1e30]), ("scale", [-1, 1, 1]), ("scale", ["a", 1, 1]),
        ("children", [index]), ("children", [99]), ("children", "x"),
    ])
    node[key] = value
    return f"node {index} {key} = {value!r}"[:120]


def _edit_scene(rng, doc, binary):
    key, value = pick(rng, [("scene", 5), ("scene", -1), ("scene", "0"), ("nodes", [99]), ("nodes", []),
                            ("nodes", [0, 0]), ("nodes", "x"), ("scenes", []), ("scenes", [5])])
    (doc if key.startswith("scene") else doc["scenes"][0])[key] = value
    return f"{key} = {value!r}"


def _edit_material(rng, doc, binary):
    """Texture side: images, textures and material references that lead nowhere or to junk."""
    images, n_views = doc.get("images", []), len(doc.get("bufferViews", []))
    options = [("texture index", 99), ("texture index", -1), ("texCoord", 1), ("texCoord", 5), ("texCoord", "0"),
               ("transform", {"offset": [float("nan"), 0], "scale": [1e30, 1e30]}), ("transform", {"rotation": "x"}),
               ("factor", [float("nan")] * 4), ("factor", [2, 2]), ("factor", "red"), ("material", "x")]
    if images:
        options += [("image", {}), ("image", {"uri": "missing.png"}), ("image", {"bufferView": 99}),
                    ("image", {"bufferView": int(rng.integers(n_views)), "mimeType": "image/png"}),
                    ("image", {"uri": "data:image/png;base64,AAAA"}), ("image", {"uri": 5}),
                    ("source", 99), ("source", -1), ("source", "0")]
    key, value = pick(rng, options)
    materials = doc.setdefault("materials", [{}])
    pbr = materials[0].setdefault("pbrMetallicRoughness", {}) if isinstance(materials[0], dict) else {}
    info = pbr.setdefault("baseColorTexture", {"index": 0}) if key in ("texture index", "texCoord", "transform") else {}
    if key == "texture index":
        info["index"] = value
    elif key == "texCoord":
        info["texCoord"] = value
    elif key == "transform":
        info.setdefault("extensions", {})["KHR_texture_transform"] = value
    elif key == "factor":
        pbr["baseColorFactor"] = value
    elif key == "material":
        materials[0] = value
    elif key == "image":
        images[int(rng.integers(len(images)))] = value
    elif doc.get("textures"):
        doc["textures"][0]["source"] = value
    return f"{key} = {value!r}"[:120]


AS_LIST = "the document is a list"


def _edit_structure(rng, doc, binary):
    key = pick(rng, ["accessors", "bufferViews", "buffers", "meshes", "nodes", "materials", "extensionsRequired", "doc"])
    value = pick(rng, [{}, [], 5, "x", None, [5], ["KHR_unknown_extension"]])
    if key == "doc":
        return AS_LIST  # the caller replaces the whole document
    doc[key] = value
    return f"{key} = {value!r}"


def _delete_key(rng, doc, binary):
    """A random key somewhere in the document removed."""
    node, path = doc, []
    while isinstance(node, (dict, list)) and node and rng.random() < 0.8:
        key = pick(rng, sorted(node)) if isinstance(node, dict) else int(rng.integers(len(node)))
        if not isinstance(node[key], (dict, list)) or not node[key] or rng.random() < 0.3:
            del node[key]
            return f"deleted {'/'.join(map(str, path + [key]))}"
        node, path = node[key], path + [key]
    return None


EDITS = (_edit_accessor, _edit_view, _edit_buffer, _edit_primitive, _edit_node, _edit_scene, _edit_material,
         _edit_structure, _delete_key)


def edit_json(rng, b: Bundle):
    """One or two structured edits of the glTF document (fields, references, types)."""
    doc, binary = gltf_parts(b)
    done = []
    for _ in range(int(rng.integers(1, 3))):
        try:
            what = pick(rng, EDITS)(rng, doc, binary)
        except (KeyError, IndexError, TypeError, AttributeError, ValueError):
            continue  # the first edit broke what the second expected: one edit is damage enough
        if what == AS_LIST:
            doc = [doc]
            done.append(what)
            break
        if what:
            done.append(what)
    return (gltf_write(b, doc, binary), "; ".join(done)) if done else None


# OBJ and PLY: text lines and headers.

def _lines(b: Bundle) -> list[str]:
    return b.files[b.entry].decode("latin-1").split("\n")


def _with_lines(b: Bundle, lines: list[str]) -> Bundle:
    return b.replace(**{b.entry: "\n".join(lines).encode("latin-1")})


def _replace_number(rng, line: str, values) -> str:
    tokens = line.split(" ")
    k = int(rng.integers(1, len(tokens))) if len(tokens) > 1 else 0
    parts = tokens[k].split("/")
    parts[int(rng.integers(len(parts)))] = str(pick(rng, values))
    tokens[k] = "/".join(parts)
    return " ".join(tokens)


def obj_faces(rng, b: Bundle):
    """A face corner's vertex, UV or normal index out of range, zero, negative or not a number."""
    lines = _lines(b)
    n = sum(line.startswith("v ") for line in lines)
    rows = [i for i, line in enumerate(lines) if line.startswith("f ")]
    for i in rng.choice(rows, int(rng.integers(1, 4))):
        lines[i] = _replace_number(rng, lines[i], ["0", n + 1, 10**11, -(n + 1), "x", "", "1.5", 2**63])
    return _with_lines(b, lines), "face indices broken"


def obj_numbers(rng, b: Bundle):
    """A vertex position, UV or normal coordinate made NaN, infinite, huge or junk."""
    lines = _lines(b)
    prefix = pick(rng, ["v ", "vt ", "vn "])
    rows = [i for i, line in enumerate(lines) if line.startswith(prefix)]
    if not rows:
        return None
    for i in rng.choice(rows, int(rng.integers(1, 4))):
        lines[i] = _replace_number(rng, lines[i], ["nan", "inf", "-inf", "1e400", "1e308", "-1e308", "x", ""])
    return _with_lines(b, lines), f"'{prefix.strip()}' numbers broken"


def text_lines(rng, b: Bundle):
    """A block of lines deleted, or junk lines inserted."""
    lines = _lines(b)
    at = int(rng.integers(len(lines)))
    if rng.random() < 0.5:
        del lines[at:at + int(rng.integers(1, 200))]
        return _with_lines(b, lines), f"lines deleted from {at}"
    junk = ["f", "f 1", "f 1 2", "v 1 2", "vt", "usemtl nowhere", "mtllib missing.mtl", "o", "s off",
            "f 1/1/1 2/2/2 3/3/3 4/4/4 5/5/5", "element vertex 3", "end_header", "\x00\xff\x80junk"]
    lines[at:at] = [pick(rng, junk) for _ in range(int(rng.integers(1, 4)))]
    return _with_lines(b, lines), f"junk lines at {at}"


def obj_material(rng, b: Bundle):
    """The material library or its texture missing, truncated, pointing nowhere or garbage."""
    mtl = next(name for name in b.files if name.endswith(".mtl"))
    texture = next(name for name in b.files if name.endswith((".png", ".jpg")))
    files = dict(b.files)
    what = pick(rng, ["no mtl", "mtl cut", "no texture", "texture cut", "texture flipped", "texture junk",
                      "map_Kd missing", "mtl junk"])
    if what == "no mtl":
        del files[mtl]
    elif what == "no texture":
        del files[texture]
    elif what == "mtl cut":
        files[mtl] = files[mtl][:int(rng.integers(len(files[mtl])))]
    elif what == "texture cut":
        files[texture] = files[texture][:int(rng.integers(len(files[texture])))]
    elif what == "texture flipped":
        files[texture] = flip(rng, files[texture], 0, 64, most=4)  # the header: sizes and types
    elif what == "texture junk":
        files[texture] = bytes(rng.integers(0, 256, 300, dtype=np.uint8))
    elif what == "map_Kd missing":
        files[mtl] = files[mtl].replace(texture.encode(), b"gone.png")
    else:
        files[mtl] = b"newmtl\nKd x y z\nmap_Kd\nmap_Kd -s 1 1\n\xff\xfe"
    return Bundle(b.kind, b.entry, files), what


def ply_header(rng, b: Bundle):
    """A header line changed: element counts, property types, the format, end_header."""
    data = b.files[b.entry]
    end = data.index(b"end_header")
    header, body = data[:end].decode("ascii").split("\n"), data[end:]
    i = int(rng.integers(len(header)))
    line = header[i]
    if line.startswith("element"):
        name, count = line.split()[1:3]
        header[i] = f"element {name} {pick(rng, [0, 1, int(count) - 1, int(count) + 1, 2 * int(count), 2**31, -1, 'x'])}"
    elif line.startswith("property"):
        header[i] = pick(rng, [line.replace("float", "double"), line.replace("float", "uchar"), line + " extra",
                               "property foo x", line.replace("uchar", "float"), line.replace("int", "short")])
    elif line.startswith("format"):
        header[i] = pick(rng, ["format binary_big_endian 1.0", "format ascii 1.0", "format binary_little_endian 1.0",
                               "format nonsense 9"])
    else:
        body = body[len(b"end_header"):] if rng.random() < 0.5 else body
        header[i] = pick(rng, ["", "comment x", "element vertex 2**31"])
    return b.replace(**{b.entry: "\n".join(header).encode() + body}), f"header line {i}: {header[i]!r}"[:120]


def ply_body(rng, b: Bundle):
    """ASCII PLY: a coordinate made NaN / huge, or a face's corner count or index out of range."""
    lines = _lines(b)
    first = lines.index("end_header") + 1
    i = int(rng.integers(first, len(lines) - 1))
    values = ["nan", "inf", "1e400", "-1", "99999", "0", "200", "x", "2.5"]
    lines[i] = _replace_number(rng, " " + lines[i], values).lstrip(" ")
    return _with_lines(b, lines), f"body line {i} broken"


MUTATIONS: dict[str, tuple[Mutation, ...]] = {
    "glb": (truncate, flip_bytes, flip_json, digits_json, edit_json, edit_json, edit_json, poison_values,
            poison_values, glb_header),
    "gltf": (truncate, flip_bytes, flip_json, digits_json, edit_json, edit_json, edit_json, poison_values,
             poison_values),
    "obj": (truncate, flip_bytes, obj_faces, obj_numbers, obj_numbers, text_lines, obj_material, obj_material),
    "ply": (truncate, flip_bytes, ply_header, ply_header, text_lines, ply_body),
}


# --- the rules, one by one (small files written here, so these run without ../shared) ----------

def quad(tmp_path, edit=None, **kwargs) -> Path:
    """test_convert_gltf's textured quad (accessors: 0 POSITION, 1 TEXCOORD_0, 2 indices), after
    `edit(glb)`, written to tmp_path/q.glb."""
    g = textured_quad(**kwargs)
    if edit is not None:
        edit(g)
    return g.write(tmp_path / "q.glb")


def _set(*keys_and_value):
    """An edit setting doc[k0][k1]...[kn] = value."""
    *keys, value = keys_and_value

    def edit(g):
        target = g.doc
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value
    return edit


def _poke(accessor: int, element: int, value, dtype):
    """An edit writing `value` into element `element` of an accessor's data."""
    def edit(g):
        a = g.doc["accessors"][accessor]
        view = g.doc["bufferViews"][a["bufferView"]]
        at = view["byteOffset"] + element * np.dtype(dtype).itemsize
        g.bin[at:at + np.dtype(dtype).itemsize] = np.array(value, dtype).tobytes()
    return edit


@pytest.mark.parametrize("edit, words", [
    (_poke(2, 4, 9, np.uint16), "accessor 2 (indices of mesh 0 primitive 0): index 9 out of range for 4 vertices"),
    (_poke(0, 4, np.nan, np.float32), "accessor 0 (POSITION of mesh 0 primitive 0): 1 vertices used by faces are non-finite"),
    (_set("accessors", 0, "count", 2**31), "accessor 0 (POSITION of mesh 0 primitive 0): 2147483648 elements of 12 bytes"),
    (_set("accessors", 2, "count", 7), "accessor 2 (indices of mesh 0 primitive 0): 7 elements of 2 bytes"),
    (_set("accessors", 0, "byteOffset", 4), "accessor 0 (POSITION of mesh 0 primitive 0): 4 elements of 12 bytes every 12 from byteOffset 4"),
    (_set("accessors", 0, "componentType", 5124), "accessor 0 (POSITION of mesh 0 primitive 0): componentType 5124, want one of"),
    (_set("accessors", 2, "componentType", 5126), "accessor 2 (indices of mesh 0 primitive 0): componentType 5126, want one of 5121, 5123, 5125"),
    (_set("accessors", 0, "type", "VEC2"), "accessor 0 (POSITION of mesh 0 primitive 0): type 'VEC2', want VEC3"),
    (_set("accessors", 1, "type", "SCALAR"), "accessor 1 (TEXCOORD_0 of mesh 0 primitive 0): type 'SCALAR', want VEC2"),
    (_set("accessors", 0, "count", "4"), "accessor 0 (POSITION of mesh 0 primitive 0): count '4' is not an integer"),
    (_set("bufferViews", 0, "byteStride", 4), "bufferView 0 byteStride 4 is smaller than an element (12 bytes)"),
    (_set("bufferViews", 0, "byteLength", 10**9), "bufferView 0: bytes 0..1000000000 run past the end of buffer 0"),
    (_set("buffers", 0, "uri", "gone.bin"), "buffer 0 file gone.bin is missing"),
    (_set("meshes", 0, "primitives", 0, "indices", 5), "indices of mesh 0 primitive 0 refers to accessor 5, but the file has 3 accessors"),
    (_set("nodes", 0, "matrix", [float("nan")] * 16), "node 0: matrix"),
    (lambda g: (_set("nodes", 0, "scale", [1e300] * 3)(g), _poke(0, 3, 3e38, np.float32)(g)),
     "node 0 places mesh 0 beyond the floating-point range"),
    (_set("nodes", 0, "children", [0]), "node 0 appears twice in the scene graph"),
    (_set("nodes", 0, "mesh", 3), "node 0 refers to mesh 3, but the file has 1 meshes"),
    (_poke(0, 0, 3e38, np.float32), "no face has a non-zero area"),  # one far corner squashes the rest
])
def test_bad_geometry_is_one_error_naming_the_object(tmp_path, edit, words):
    path = quad(tmp_path, edit)
    start = time.perf_counter()
    with pytest.raises(InputError) as info:
        load_mesh(path)
    assert time.perf_counter() - start < 2.0, "sizes are checked before anything is allocated"
    message = str(info.value)
    assert message.startswith(f"{path}: ") and words in message and "\n" not in message, message


@pytest.mark.parametrize("edit, words", [
    (_set("textures", 0, "source", 4), "texture 0 refers to image 4, but the file has 1 images; using the flat colour"),
    (_set("materials", 0, "pbrMetallicRoughness", "baseColorTexture", "index", 2), "refers to texture 2"),
    (_set("images", 0, {"uri": "gone.png"}), "image 0 file gone.png is missing; using the flat colour"),
    (_set("images", 0, {"uri": "data:image/png;base64,AAAA"}), "image 0 (data:image/png;base64,AAAA) cannot be decoded (not an image format"),
    (_set("meshes", 0, "primitives", 0, "material", 4), "refers to material 4, but the file has 1 materials; using white"),
])
def test_bad_texture_side_is_a_warning_and_the_flat_colour(tmp_path, edit, words):
    mesh = load_mesh(quad(tmp_path, edit, factor=(0.2, 0.5, 1.0, 1.0), texture=quadrant_png()))
    assert any(words in w for w in mesh.warnings), mesh.warnings
    assert all(m.texture is None for m in mesh.materials)


def test_non_finite_uvs_and_colours_are_cleaned_with_a_warning(tmp_path):
    colours = (np.ones((4, 3), np.float32), FLOAT, False)
    path = quad(tmp_path, lambda g: (_poke(1, 0, np.nan, np.float32)(g), _poke(2, 5, np.inf, np.float32)(g)),
                extra_attributes={"COLOR_0": colours})
    mesh = load_mesh(path)
    assert np.isnan(mesh.uv[0]).all() and np.isnan(mesh.uv[1]).all(), "both faces use vertex 0"
    assert mesh.colors is not None and np.isfinite(mesh.colors).all()
    assert any("accessor 1 (TEXCOORD_0 of mesh 0 primitive 0): 2 faces have non-finite" in w for w in mesh.warnings)
    assert any("accessor 2 (COLOR_0 of mesh 0 primitive 0): 1 vertex colours are non-finite" in w for w in mesh.warnings)
    assert convert_mesh(path, resolution=32).gim.valid_pixels > 0


def test_unused_non_finite_vertex_is_no_error(tmp_path):
    positions = np.concatenate([QUAD_POSITIONS, [[np.nan, 0, 0]]]).astype(np.float32)
    uv = np.concatenate([QUAD_UV, [[0, 0]]]).astype(np.float32)
    mesh = load_mesh(quad(tmp_path, positions=positions, uv=uv))
    assert mesh.num_faces == 2 and np.isfinite(mesh.corners).all()


def _obj(tmp_path, vertices: list[str], faces: list[str], uvs: list[str] = ()) -> Path:
    path = tmp_path / "m.obj"
    path.write_text("\n".join([f"v {v}" for v in vertices] + [f"vt {t}" for t in uvs] + [f"f {f}" for f in faces]) + "\n")
    return path


QUAD_V = ["0 0 0", "1 0 0", "1 1 0", "0 1 0"]


@pytest.mark.parametrize("vertices, faces, words", [
    (QUAD_V[:3] + ["nan 1 0"], ["1 2 3", "1 3 4"], "1 vertices used by faces are non-finite (NaN or infinite), the first is vertex 3"),
    (QUAD_V[:3] + ["1e308 1 0", "-1e308 0 0"], ["1 2 3", "1 3 4", "5 1 2"], "span more than the floating-point range"),
    (["0 0 0", "1 0 0", "2 0 0"], ["1 2 3"], "no face has a non-zero area"),
])
def test_bad_obj_is_one_error_naming_the_file(tmp_path, vertices, faces, words):
    path = _obj(tmp_path, vertices, faces)
    with pytest.raises(InputError, match=re.escape(f"{path}: ") + ".*" + re.escape(words)):
        load_mesh(path)


def test_obj_with_non_finite_uvs_loses_them_on_those_faces(tmp_path):
    path = _obj(tmp_path, QUAD_V, ["1/1 2/2 3/3", "1/1 3/3 4/4"], ["0 0", "1 0", "1 1", "nan 1"])
    mesh = load_mesh(path)
    assert np.isnan(mesh.uv).all(axis=(1, 2)).tolist() == [False, True]
    assert any("1 faces have non-finite" in w for w in mesh.warnings), mesh.warnings


def test_ply_face_index_out_of_range_and_trimesh_noise(tmp_path):
    path = tmp_path / "m.ply"
    header = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
    header += "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
    path.write_text(header + "\n".join(QUAD_V) + "\n3 0 1 2\n3 0 2 7\n")
    with pytest.raises(InputError, match=re.escape(f"{path}: face 1 refers to vertex 7, out of range for 4 vertices")):
        load_mesh(path)


def test_garbage_texture_beside_an_obj_is_a_warning(tmp_path):
    path = _obj(tmp_path, QUAD_V, ["1/1 2/2 3/3", "1/1 3/3 4/4"], ["0 0", "1 0", "1 1", "0 1"])
    path.write_text("mtllib m.mtl\nusemtl a\n" + path.read_text())
    (tmp_path / "m.mtl").write_text("newmtl a\nmap_Kd t.png\n")
    (tmp_path / "t.png").write_bytes(b"no png at all" * 10)
    mesh = load_mesh(path)
    assert any("texture t.png named by m.mtl cannot be decoded" in w for w in mesh.warnings), mesh.warnings
    (tmp_path / "t.png").write_bytes(quadrant_png()[:100])  # a real header, its pixels cut short
    mesh = load_mesh(path)
    assert any("its texture cannot be decoded" in w for w in mesh.warnings), mesh.warnings
    assert convert_mesh(path, resolution=32).gim.valid_pixels > 0


# --- cases and the run --------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    name: str
    bundle: Bundle


def make_cases(seed: int = SEED, count: int = NUM_CASES) -> list[Case]:
    """The unchanged sources (each must convert), then `count` seeded mutations of them."""
    srcs = sources()
    names = sorted(srcs)
    weights = np.array([srcs[n][1] for n in names], float)
    rng = np.random.default_rng(seed)
    cases = [Case(f"original {n}", srcs[n][0]) for n in names]
    while len(cases) < len(names) + count:
        name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
        bundle = srcs[name][0]
        done = pick(rng, MUTATIONS[bundle.kind])(rng, bundle)
        if done is not None:
            cases.append(Case(f"{len(cases) - len(names):03d} {name}: {done[1]}", done[0]))
    return cases


class CaseTimeout(Exception):
    pass


def _timeout(signum, frame):
    raise CaseTimeout(f"over {3 * CASE_SECONDS:.0f} s")


def run_case(case: Case, where) -> tuple[str, str | None]:
    """Convert the case's files in `where` through the CLI -> ("converted" or "error", the
    problem or None). A hang is cut off by an alarm (it surfaces as an internal error)."""
    from click.testing import CliRunner

    from gimdiff_cli.cli import main
    from gimdiff_cli.gim import load_gim

    where.mkdir()
    for name, data in case.bundle.files.items():
        (where / name).write_bytes(data)
    out = where / "out.npz"
    # CPU time, not wall time: a hang is a busy loop here, and a busy machine (CI, parallel
    # tests) must not turn a normal case into a "slow" one.
    previous = signal.signal(signal.SIGPROF, _timeout)
    signal.setitimer(signal.ITIMER_PROF, 3 * CASE_SECONDS)
    start = time.process_time()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = CliRunner().invoke(main, ["convert", str(where / case.bundle.entry), "-o", str(out),
                                               "--resolution", str(RESOLUTION)])
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.signal(signal.SIGPROF, previous)
    seconds = time.process_time() - start
    lines = result.stderr.strip().splitlines()
    if seconds > CASE_SECONDS:
        return "slow", f"took {seconds:.1f} s"
    stray = [f"{w.filename.split('gimdiff_cli/')[-1]}:{w.lineno}: {w.message}" for w in caught
             if "gimdiff_cli" in w.filename and (w.filename.split("gimdiff_cli/")[-1], str(w.message)) not in KNOWN_WARNINGS]
    if stray:
        return "warned", "; ".join(stray)
    if result.exit_code == 0:
        try:
            gim = load_gim(out)
        except Exception as e:
            return "bad output", f"exit 0 but the GIM does not load: {type(e).__name__}: {e}"
        return ("converted", None) if gim.valid_pixels > 0 else ("bad output", "exit 0 with an empty GIM")
    one_line = len(lines) == 1 and lines[0].startswith("gimdiff: error: ")
    clean = one_line and "internal error" not in result.output and "Traceback" not in result.output
    if result.exit_code == 1 and clean and str(where) in lines[0]:
        return "error", None
    return "failed", f"exit {result.exit_code}: {result.output.strip()[-400:]}"


def run_cases(cases: list[Case], tmp_path) -> Counter:
    outcomes: Counter = Counter()
    problems = []
    for i, case in enumerate(cases):
        outcome, problem = run_case(case, tmp_path / f"case{i:03d}")
        outcomes[outcome] += 1
        if problem is not None:
            problems.append(f"{case.name}: {outcome}: {problem}")
        if case.name.startswith("original") and outcome != "converted":
            problems.append(f"{case.name}: the unchanged file must convert")
    print(f"{len(cases)} cases: {dict(outcomes)}")
    assert not problems, f"{len(problems)} of {len(cases)} cases:\n" + "\n".join(problems)
    return outcomes


@pytest.fixture(autouse=True)
def _no_debug(monkeypatch):
    monkeypatch.delenv("GIMDIFF_DEBUG", raising=False)  # it would turn internal errors into tracebacks


@needs_shared
def test_cases_are_seeded_and_varied():
    a, b = make_cases(count=40), make_cases(count=40)
    assert [c.name for c in a] == [c.name for c in b]
    assert all(x.bundle.files == y.bundle.files for x, y in zip(a, b))
    assert len({c.name.split(":")[0].split()[1] for c in a}) >= 6, "several sources"


@needs_shared
def test_mutated_files_convert_or_fail_in_one_line(tmp_path):
    outcomes = run_cases(make_cases(), tmp_path)
    assert outcomes["converted"] > 50 and outcomes["error"] > 100, "the mutations both break and spare files"


@needs_shared
@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_more_mutated_files_convert_or_fail_in_one_line(tmp_path, seed):
    run_cases(make_cases(seed=seed), tmp_path)


def test_mesh_of_slivers_without_uvs_is_no_internal_error(tmp_path):
    """What a real 94-part camera hit: faces without usable UVs that are all slivers (height ~1e-6
    of their length, area far above charts.MIN_FACE_AREA) go to xatlas alone, which answers NaN,
    and pack.py's ConvexHull raised "points contain NaN or infinite values". Finite input: the
    loader cannot see it coming; charts.py counts such faces as degenerate."""
    path = _obj(tmp_path, ["0 0 0", "1 0 0", "0.5 1e-6 0", "3 0 0", "4 0 0", "3.5 1e-6 0"], ["1 2 3", "4 5 6"])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no NaN is welded, cast or packed on the way
        with pytest.raises(InputError, match="no face has a non-zero area"):
            convert_mesh(path, resolution=32)


def test_sliver_beside_real_faces_is_degenerate_and_never_reaches_xatlas(tmp_path, monkeypatch):
    """A face without UVs thinner than charts.SLIVER_ASPECT of its length counts as degenerate
    before xatlas is called, so xatlas only ever sees faces it can chart."""
    import gimdiff_cli.convert.charts as charts

    handed = []
    real_unwrap = charts._xatlas_uvs
    monkeypatch.setattr(charts, "_xatlas_uvs", lambda corners, pos_id: handed.append(len(corners)) or real_unwrap(corners, pos_id))
    path = _obj(tmp_path, QUAD_V + ["3 0 0", "4 0 0", "3.5 1e-6 0"], ["1 2 3", "1 3 4", "5 6 7"])
    res = convert_mesh(path, resolution=32)
    assert handed == [2], "the quad's two faces alone go to xatlas"
    assert res.report["degenerate_faces"] == 1
    assert res.gim.valid_pixels > 0
