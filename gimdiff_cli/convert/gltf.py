"""Read glTF 2.0 (.gltf + buffers, .glb) into placed triangle parts with their base colours.

Its own reader, because what a geometry image needs from glTF is exactly what general loaders
drop: normalized and sparse accessors (KHR_mesh_quantization), the UV set a base-colour texture
names (`texCoord`), KHR_texture_transform, and COLOR_0 next to a texture. What it reads:

- the default scene's node tree (matrix or TRS), each mesh once per node that uses it;
- triangles, strips and fans (points and lines are skipped), indexed or not;
- accessors of every component type, strided, `normalized`, sparse;
- KHR_draco_mesh_compression (DracoPy), KHR_mesh_quantization;
- base colour: pbrMetallicRoughness's factor and texture (KHR_materials_pbrSpecularGlossiness's
  diffuse when there is no pbrMetallicRoughness), its texCoord and KHR_texture_transform; images
  embedded, in data URIs or beside the file, PNG, JPEG or WebP (also as EXT_texture_webp);
- COLOR_0 (linear RGB; alpha dropped).

A required extension outside these gives one InputError naming the file and the extension.
"""

from __future__ import annotations

import base64
import io
import json
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from gimdiff_cli.convert.load import Material, Part
from gimdiff_cli.errors import InputError

# Extensions read here, or safe to ignore for positions and base colour (other material models
# change shading, not the base colour). Anything else in `extensionsRequired` is refused.
SUPPORTED_EXTENSIONS = frozenset({
    "KHR_draco_mesh_compression", "KHR_mesh_quantization", "KHR_texture_transform",
    "EXT_texture_webp", "KHR_lights_punctual", "KHR_materials_variants",
})
SUPPORTED_PREFIXES = ("KHR_materials_",)

_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
           5126: np.float32}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_TRIANGLES, _STRIP, _FAN = 4, 5, 6
_GLB_MAGIC, _CHUNK_JSON, _CHUNK_BIN = b"glTF", 0x4E4F534A, 0x004E4942


def read_gltf(path: Path) -> tuple[list[Part], list[Material], list[str]]:
    """`path` (.gltf or .glb) -> (parts in the file's units, after node transforms; materials;
    warnings). InputError for anything unreadable, naming the file."""
    try:
        doc, glb_bin = _document(path)
        _check_required(path, doc)
        return _Reader(path, doc, glb_bin).read()
    except InputError:
        raise
    except (KeyError, IndexError, TypeError, ValueError, struct.error) as e:  # a malformed document
        raise InputError(f"{path}: cannot read as a mesh (malformed glTF, {type(e).__name__}: {e})") from None


def _document(path: Path) -> tuple[dict, bytes | None]:
    """The JSON document and a GLB's binary chunk (None for .gltf)."""
    data = path.read_bytes()
    if data[:4] != _GLB_MAGIC:
        try:
            return json.loads(data.decode("utf-8-sig")), None
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{path}: cannot read as a mesh (not glTF JSON or GLB, {type(e).__name__}: {e})") from None
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise InputError(f"{path}: cannot read as a mesh (GLB version {version}, want 2)")
    doc, binary, offset = None, None, 12
    while offset + 8 <= min(length, len(data)):  # chunks: (byte length, type, data), 4-byte aligned
        size, kind = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8:offset + 8 + size]
        if kind == _CHUNK_JSON and doc is None:
            doc = json.loads(chunk.decode("utf-8"))
        elif kind == _CHUNK_BIN and binary is None:
            binary = chunk
        offset += 8 + size
    if doc is None:
        raise InputError(f"{path}: cannot read as a mesh (GLB without a JSON chunk)")
    return doc, binary


def _check_required(path: Path, doc: dict) -> None:
    for name in doc.get("extensionsRequired", []):
        if name not in SUPPORTED_EXTENSIONS and not name.startswith(SUPPORTED_PREFIXES):
            raise InputError(f"{path}: requires the glTF extension {name}, which gimdiff cannot read")


def texture_transform(info: dict) -> np.ndarray:
    """KHR_texture_transform of a textureInfo -> (2, 3) matrix M with uv' = M @ (u, v, 1), in
    glTF's UV space (v down): translation x rotation x scale, as the extension defines."""
    t = info.get("extensions", {}).get("KHR_texture_transform", {})
    (ox, oy), r, (sx, sy) = t.get("offset", (0.0, 0.0)), float(t.get("rotation", 0.0)), t.get("scale", (1.0, 1.0))
    c, s = np.cos(r), np.sin(r)
    return np.array([[c * sx, s * sy, ox], [-s * sx, c * sy, oy]], np.float64)


def texcoord_index(info: dict) -> int:
    """The TEXCOORD_n set a textureInfo samples: KHR_texture_transform's texCoord overrides its own."""
    t = info.get("extensions", {}).get("KHR_texture_transform", {})
    return int(t.get("texCoord", info.get("texCoord", 0)))


def normalize_integers(values: np.ndarray) -> np.ndarray:
    """A `normalized` accessor's integers -> float64: unsigned n-bit to [0, 1] (x / (2^n - 1)),
    signed to [-1, 1] (max(x / (2^(n-1) - 1), -1)), as glTF defines."""
    info = np.iinfo(values.dtype)
    return np.maximum(values.astype(np.float64) / info.max, -1.0)


def node_matrix(node: dict) -> np.ndarray:
    """A node's local transform -> (4, 4): its column-major `matrix`, else T @ R @ S."""
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = rot * np.asarray(node.get("scale", (1.0, 1.0, 1.0)), np.float64)
    m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return m


def triangles(mode: int, indices: np.ndarray) -> np.ndarray:
    """Vertex indices (N,) of a triangle list, strip or fan -> (F, 3) faces, counter-clockwise as
    drawn (every other strip triangle swapped, as glTF defines)."""
    if mode == _TRIANGLES:
        return indices[:len(indices) // 3 * 3].reshape(-1, 3)
    k = np.arange(max(len(indices) - 2, 0))
    if mode == _STRIP:
        odd = (k % 2).astype(bool)
        return np.stack([indices[k], indices[np.where(odd, k + 2, k + 1)], indices[np.where(odd, k + 1, k + 2)]], 1)
    return np.stack([np.full_like(k, indices[0]) if len(k) else k, indices[k + 1], indices[k + 2]], 1)


class _Reader:
    """One document: buffers, accessors, images and materials decoded once, on demand."""

    def __init__(self, path: Path, doc: dict, glb_bin: bytes | None):
        self.path, self.doc, self.glb_bin = path, doc, glb_bin
        self.warnings: list[str] = []
        self._buffers: dict[int, bytes] = {}
        self._materials: dict[int, tuple[Material, dict | None]] = {}
        self._meshes: dict[int, list[tuple]] = {}

    def read(self) -> tuple[list[Part], list[Material], list[str]]:
        parts = []
        for mesh, world in self._placed_meshes():
            flip = np.linalg.det(world[:3, :3]) < 0  # a mirroring node reverses the winding
            for positions, faces, uv, colors, material in self._mesh(mesh):
                f = faces[:, ::-1] if flip else faces
                v = positions @ world[:3, :3].T + world[:3, 3]
                parts.append(Part(corners=v[f], uv=uv[f] if uv is not None else np.full((len(f), 3, 2), np.nan),
                                  colors=colors[f] if colors is not None else None, material=material))
        order = list(dict.fromkeys(p.material for p in parts))  # numbered by first use, as trimesh does
        remap = {key: i for i, key in enumerate(order)}
        parts = [Part(p.corners, p.uv, p.colors, remap[p.material]) for p in parts]
        return parts, [self._materials[k][0] for k in order], self.warnings

    # --- scene graph -----------------------------------------------------------------------
    def _placed_meshes(self):
        """(mesh index, (4, 4) world transform) for every node of the default scene with a mesh."""
        nodes = self.doc.get("nodes", [])
        scenes = self.doc.get("scenes", [])
        if scenes:
            roots = list(scenes[self.doc.get("scene", 0)].get("nodes", []))
        else:  # no scene: every node that is nobody's child, or the bare meshes
            children = {c for n in nodes for c in n.get("children", [])}
            roots = [i for i in range(len(nodes)) if i not in children]
            if not nodes:
                yield from ((i, np.eye(4)) for i in range(len(self.doc.get("meshes", []))))
                return
        # A stack popped from the end, children pushed in order: the order trimesh walks the tree
        # in, so that faces (and so charts and layouts) come in the order earlier versions gave.
        stack, seen = [(i, np.eye(4)) for i in roots], set()
        while stack:
            index, parent = stack.pop()
            if index in seen:  # a cycle would never end; glTF forbids them
                raise InputError(f"{self.path}: node {index} appears twice in the scene graph")
            seen.add(index)
            node = nodes[index]
            world = parent @ node_matrix(node)
            if "mesh" in node:
                yield node["mesh"], world
            stack.extend((c, world) for c in node.get("children", []))

    # --- meshes ----------------------------------------------------------------------------
    def _mesh(self, index: int) -> list[tuple]:
        """Primitives of mesh `index` -> [(positions (V, 3), faces (F, 3) int64, uv (V, 2) v up or
        None, colors (V, 3) linear or None, material key)], decoded once for all its instances."""
        if index not in self._meshes:
            self._meshes[index] = [p for p in map(self._primitive, self.doc["meshes"][index]["primitives"]) if p]
        return self._meshes[index]

    def _primitive(self, prim: dict):
        mode = prim.get("mode", _TRIANGLES)
        attrs = prim.get("attributes", {})
        if mode not in (_TRIANGLES, _STRIP, _FAN) or "POSITION" not in attrs:
            return None
        decoded = self._draco(prim) if "KHR_draco_mesh_compression" in prim.get("extensions", {}) else {}
        positions = self._accessor(attrs["POSITION"], decoded).astype(np.float64)
        if "indices" in prim:
            indices = self._accessor(prim["indices"], decoded).astype(np.int64).ravel()
        else:
            indices = np.arange(len(positions), dtype=np.int64)
        if len(indices) and (indices.min() < 0 or indices.max() >= len(positions)):
            raise InputError(f"{self.path}: an index is outside the {len(positions)} vertices of its primitive")
        faces = triangles(mode, indices)
        key = prim.get("material", -1)
        material, texinfo = self._material(key)
        uv_set = texcoord_index(texinfo) if texinfo is not None else 0
        uv = None
        if f"TEXCOORD_{uv_set}" in attrs:
            uv = self._accessor(attrs[f"TEXCOORD_{uv_set}"], decoded).astype(np.float64)[:, :2]
            if texinfo is not None:
                m = texture_transform(texinfo)
                uv = uv @ m[:, :2].T + m[:, 2]
            uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)  # glTF's v runs down; ours up
        colors = None
        if "COLOR_0" in attrs:
            colors = self._accessor(attrs["COLOR_0"], decoded).astype(np.float64)[:, :3]
        for name, a in (("TEXCOORD", uv), ("COLOR_0", colors)):
            if a is not None and len(a) != len(positions):
                raise InputError(f"{self.path}: {name} has {len(a)} values for {len(positions)} vertices")
        return positions, faces, uv, colors, key

    def _draco(self, prim: dict) -> dict[int, np.ndarray]:
        """Decode a KHR_draco_mesh_compression primitive -> {accessor index: values}."""
        try:
            import DracoPy
        except ImportError:
            raise InputError(f"{self.path}: KHR_draco_mesh_compression needs DracoPy (pip install DracoPy)") from None
        ext = prim["extensions"]["KHR_draco_mesh_compression"]
        data = bytes(self._view(ext["bufferView"]))
        try:
            mesh = DracoPy.decode(data)
        except Exception as e:  # DracoPy raises its own types for a corrupt stream
            raise InputError(f"{self.path}: cannot decode Draco data ({type(e).__name__}: {e})") from None
        by_id = {a["unique_id"]: np.asarray(a["data"]) for a in getattr(mesh, "attributes", [])}
        out = {prim["attributes"][name]: by_id[uid].reshape(len(by_id[uid]), -1)
               for name, uid in ext.get("attributes", {}).items() if name in prim["attributes"] and uid in by_id}
        if "indices" in prim and getattr(mesh, "faces", None) is not None:
            out[prim["indices"]] = np.asarray(mesh.faces).reshape(-1, 1)
        return out

    # --- binary data -----------------------------------------------------------------------
    def _buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            buf = self.doc["buffers"][index]
            if "uri" in buf:
                data = self._uri(buf["uri"], "buffer")
            elif index == 0 and self.glb_bin is not None:
                data = self.glb_bin
            else:
                raise InputError(f"{self.path}: buffer {index} has no data")
            if len(data) < buf.get("byteLength", 0):
                raise InputError(f"{self.path}: buffer {index} holds {len(data)} bytes, "
                                 f"the file says {buf['byteLength']}")
            self._buffers[index] = data
        return self._buffers[index]

    def _uri(self, uri: str, what: str) -> bytes:
        """A data: URI's bytes or a file's beside the document."""
        if uri.startswith("data:"):
            return base64.b64decode(uri.split(",", 1)[1])
        file = self.path.parent / unquote(uri)
        if not file.is_file():
            raise InputError(f"{self.path}: {what} file {uri} is missing")
        return file.read_bytes()

    def _view(self, index: int) -> memoryview:
        view = self.doc["bufferViews"][index]
        start = view.get("byteOffset", 0)
        data = memoryview(self._buffer(view["buffer"]))[start:start + view["byteLength"]]
        if len(data) < view["byteLength"]:
            raise InputError(f"{self.path}: bufferView {index} runs past the end of its buffer")
        return data

    def _elements(self, view_index: int, offset: int, count: int, width: int, dtype) -> np.ndarray:
        """(count, width) elements of `dtype` from a bufferView, at `offset` bytes, with its byteStride."""
        data = self._view(view_index)
        row = width * np.dtype(dtype).itemsize
        stride = self.doc["bufferViews"][view_index].get("byteStride", row)
        end = offset + (count - 1) * stride + row if count else offset
        if end > len(data):
            raise InputError(f"{self.path}: an accessor runs past the end of bufferView {view_index}")
        raw = np.frombuffer(data, np.uint8, count=end - offset, offset=offset) if count else np.zeros(0, np.uint8)
        rows = np.lib.stride_tricks.as_strided(raw, (count, row), (stride, 1)) if count else raw.reshape(0, row)
        return np.ascontiguousarray(rows).view(dtype).reshape(count, width)

    def _accessor(self, index: int, decoded: dict[int, np.ndarray]) -> np.ndarray:
        """Accessor `index` -> (count, width) array: Draco data, else its bufferView (zeros without
        one), sparse substitutions applied, `normalized` integers as float64."""
        a = self.doc["accessors"][index]
        dtype, width, count = _DTYPES[a["componentType"]], _WIDTHS[a["type"]], a["count"]
        if index in decoded:
            values = decoded[index]
        elif "bufferView" in a:
            values = self._elements(a["bufferView"], a.get("byteOffset", 0), count, width, dtype)
        else:
            values = np.zeros((count, width), dtype)
        sparse = a.get("sparse")
        if sparse:
            ind, val = sparse["indices"], sparse["values"]
            where = self._elements(ind["bufferView"], ind.get("byteOffset", 0), sparse["count"], 1,
                                   _DTYPES[ind["componentType"]]).ravel().astype(np.int64)
            if len(where) and (where.min() < 0 or where.max() >= count):
                raise InputError(f"{self.path}: a sparse index of accessor {index} is outside its {count} elements")
            values = values.copy()
            values[where] = self._elements(val["bufferView"], val.get("byteOffset", 0), sparse["count"], width, dtype)
        if a.get("normalized") and values.dtype.kind in "iu":
            values = normalize_integers(values)
        return values

    # --- materials and images --------------------------------------------------------------
    def _material(self, key: int) -> tuple[Material, dict | None]:
        """Material `key` (-1: glTF's default, white) -> (Material, its base-colour textureInfo or None)."""
        if key not in self._materials:
            m = self.doc["materials"][key] if key >= 0 else {"name": "default"}
            pbr = m.get("pbrMetallicRoughness")
            sg = m.get("extensions", {}).get("KHR_materials_pbrSpecularGlossiness")
            if pbr is None and sg is not None:
                factor, info = sg.get("diffuseFactor", (1.0, 1.0, 1.0, 1.0)), sg.get("diffuseTexture")
            else:
                pbr = pbr or {}
                factor, info = pbr.get("baseColorFactor", (1.0, 1.0, 1.0, 1.0)), pbr.get("baseColorTexture")
            name = m.get("name") or f"material_{key}"
            texture = self._texture(info["index"], name) if info is not None else None
            self._materials[key] = (Material(name=name, texture=texture, factor=np.asarray(factor, np.float64)), info)
        return self._materials[key]

    def _texture(self, index: int, material: str) -> np.ndarray | None:
        """Texture `index` -> (H, W, 3) uint8 sRGB, or None with a warning (the factor alone is used)."""
        tex = self.doc["textures"][index]
        ext = tex.get("extensions", {})
        source = ext["EXT_texture_webp"]["source"] if "EXT_texture_webp" in ext else tex.get("source")
        if source is None:
            self.warnings.append(f"{self.path}: texture {index} of material {material} has no image "
                                 f"gimdiff can read ({', '.join(ext) or 'no source'}); using the flat colour")
            return None
        image = self.doc["images"][source]
        try:
            data = bytes(self._view(image["bufferView"])) if "bufferView" in image else self._uri(image["uri"], "image")
        except InputError as e:
            self.warnings.append(f"{e}; using the flat colour of material {material}")
            return None
        from PIL import Image

        try:
            with Image.open(io.BytesIO(data)) as im:
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
        except Exception as e:  # pillow raises many types for an unknown or corrupt image
            self.warnings.append(f"{self.path}: image {source} ({image.get('mimeType', image.get('uri', '?'))}) "
                                 f"cannot be decoded ({type(e).__name__}); using the flat colour of material {material}")
            return None
