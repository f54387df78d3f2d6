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

Bad data never gets past this module (issue 15, item 3). The rule:

- geometry (scene, nodes, meshes, primitives, accessors, bufferViews, buffers) must be intact:
  a dangling reference, a field of the wrong type, an unknown componentType, an accessor type that
  does not fit its attribute, bytes past the end of a view or buffer, an index past the vertices,
  a NaN or infinite position or transform is an InputError naming the object
  (``x.glb: accessor 3 (indices of mesh 0 primitive 1): index 9123 out of range for 400 vertices``).
  Sizes are checked against the bytes that hold them before anything is allocated.
- the base colour is best effort: a material, texture or image that is missing, out of range or
  undecodable, or a non-finite factor or texture transform, gives a warning and the flat colour
  (white for a material that is not there); the geometry is still right.
- texture coordinates that are not finite (or absurd, see load.MAX_UV) leave their faces without
  UVs (xatlas unwraps them), and non-finite vertex colours become white, each with a warning.
"""

from __future__ import annotations

import base64
import binascii
import json
import struct
from pathlib import Path
from typing import NoReturn
from urllib.parse import unquote

import numpy as np

from gimdiff_cli.convert.source import MAX_FACES, Material, Part, clean_colors, clean_uv, decode_rgb, reason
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
_INDEX_TYPES = (5121, 5123, 5125)  # indices and sparse indices: unsigned integers only
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
# What each attribute read here may be (other attributes are never decoded, so never checked).
_ATTRIBUTE_TYPES = {"POSITION": ("VEC3",), "TEXCOORD": ("VEC2",), "COLOR_0": ("VEC3", "VEC4")}
_TRIANGLES, _STRIP, _FAN = 4, 5, 6
_GLB_MAGIC, _CHUNK_JSON, _CHUNK_BIN = b"glTF", 0x4E4F534A, 0x004E4942
_SINGULAR = {"accessors": "accessor", "bufferViews": "bufferView", "buffers": "buffer", "meshes": "mesh",
             "nodes": "node", "scenes": "scene", "materials": "material", "textures": "texture",
             "images": "image"}
# A malformed document can still fail in ways no check below foresees (a list where an object
# belongs, deep in an extension): those become one "malformed glTF" line, never a traceback.
_MALFORMED = (KeyError, IndexError, TypeError, ValueError, AttributeError, OverflowError, struct.error)


def read_gltf(path: Path, max_faces: int = MAX_FACES) -> tuple[list[Part], list[Material], list[str]]:
    """`path` (.gltf or .glb) -> (parts in the file's units, after node transforms; materials;
    warnings). InputError for anything unreadable, naming the file (module docstring); more than
    `max_faces` placed faces are refused before they are built."""
    try:
        doc, glb_bin = _document(path)
        _check_required(path, doc)
        return _Reader(path, doc, glb_bin, max_faces).read()
    except InputError:
        raise
    except _MALFORMED as e:
        raise InputError(f"{path}: cannot read as a mesh (malformed glTF, {reason(e)})") from None


def _document(path: Path) -> tuple[dict, bytes | None]:
    """The JSON document and a GLB's binary chunk (None for .gltf)."""
    data = path.read_bytes()
    try:
        if data[:4] != _GLB_MAGIC:
            doc, binary = json.loads(data.decode("utf-8-sig")), None
        else:
            doc, binary = _glb_chunks(path, data)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise InputError(f"{path}: cannot read as a mesh (not glTF JSON or GLB, {reason(e)})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: cannot read as a mesh (the glTF JSON is a {type(doc).__name__}, not an object)")
    return doc, binary


def _glb_chunks(path: Path, data: bytes) -> tuple[dict | None, bytes | None]:
    if len(data) < 12:
        raise InputError(f"{path}: cannot read as a mesh (GLB of {len(data)} bytes, shorter than its header)")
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
            binary = chunk  # a short one is caught where a buffer's byteLength is checked
        offset += 8 + size
    if doc is None:
        raise InputError(f"{path}: cannot read as a mesh (GLB without a JSON chunk)")
    return doc, binary


def _check_required(path: Path, doc: dict) -> None:
    required = doc.get("extensionsRequired", [])
    if not isinstance(required, list):
        raise InputError(f"{path}: extensionsRequired is a {type(required).__name__}, not a list")
    for name in required:
        if not isinstance(name, str) or (name not in SUPPORTED_EXTENSIONS and not name.startswith(SUPPORTED_PREFIXES)):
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


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _json_kind(value) -> str:
    """What a JSON value is, for messages: "a list", "null", "the string 'x'", "the number 5"."""
    if value is None or isinstance(value, bool):
        return json.dumps(value)
    if isinstance(value, (str, int, float)):
        return f"the {'string' if isinstance(value, str) else 'number'} {json.dumps(value)[:40]}"
    return "a list" if isinstance(value, list) else "an object"


def _finite_numbers(value, length: int) -> bool:
    """Whether `value` is a list of `length` finite JSON numbers."""
    return (isinstance(value, (list, tuple)) and len(value) == length
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
            and bool(np.isfinite(np.asarray(value, np.float64)).all()))


class _Reader:
    """One document: buffers, accessors, images and materials decoded once, on demand."""

    def __init__(self, path: Path, doc: dict, glb_bin: bytes | None, max_faces: int = MAX_FACES):
        self.path, self.doc, self.glb_bin, self.max_faces = path, doc, glb_bin, max_faces
        self.warnings: list[str] = []
        self._buffers: dict[int, bytes] = {}
        self._materials: dict[int, tuple[Material, dict | None]] = {}
        self._meshes: dict[int, list[tuple]] = {}

    def read(self) -> tuple[list[Part], list[Material], list[str]]:
        parts, faces_so_far = [], 0
        for node, mesh, world in self._placed_meshes():
            with np.errstate(all="ignore"):  # a huge (finite) scale overflows det: the sign is still right
                flip = np.linalg.det(world[:3, :3]) < 0  # a mirroring node reverses the winding
            user = f"node {node}" if node >= 0 else "the document"
            for positions, faces, uv, colors, material in self._mesh(mesh, user):
                faces_so_far += len(faces)  # counted before building: instancing multiplies faces
                if faces_so_far > self.max_faces:
                    self._fail(f"over {self.max_faces:,} faces once its nodes place their meshes")
                f = faces[:, ::-1] if flip else faces
                with np.errstate(over="ignore", invalid="ignore"):
                    v = positions @ world[:3, :3].T + world[:3, 3]
                if not np.isfinite(v[np.unique(f)]).all():
                    self._fail(f"node {node} places mesh {mesh} beyond the floating-point range")
                parts.append(Part(corners=v[f], uv=uv[f] if uv is not None else np.full((len(f), 3, 2), np.nan),
                                  colors=colors[f] if colors is not None else None, material=material))
        order = list(dict.fromkeys(p.material for p in parts))  # numbered by first use, as trimesh does
        remap = {key: i for i, key in enumerate(order)}
        parts = [Part(p.corners, p.uv, p.colors, remap[p.material]) for p in parts]
        return parts, [self._materials[k][0] for k in order], self.warnings

    # --- checked access to the document ----------------------------------------------------
    def _fail(self, message: str) -> NoReturn:
        raise InputError(f"{self.path}: {message}")

    def _item(self, kind: str, index, where: str) -> dict:
        """doc[kind][index], which `where` refers to, as a JSON object; InputError otherwise."""
        items = self.doc.get(kind)
        name = _SINGULAR[kind]
        count = len(items) if isinstance(items, list) else 0
        if not _is_int(index) or not 0 <= index < count:
            self._fail(f"{where} refers to {name} {index!r}, but the file has {count} {kind}")
        return self._as_object(items[index], f"{name} {index}")

    def _int(self, obj: dict, key: str, where: str, default: int | None = None, low: int = 0) -> int:
        """obj[key] (or `default` when absent) as an integer >= `low`; InputError naming `where`."""
        value = obj.get(key, default)
        if value is None:
            self._fail(f"{where} has no {key}")
        if not _is_int(value) or value < low:
            self._fail(f"{where}: {key} {value!r} is not an integer >= {low}")
        return value

    def _list(self, obj: dict, key: str, where: str) -> list:
        value = obj.get(key, [])
        if not isinstance(value, list):
            self._fail(f"{where}: {key} is {_json_kind(value)}, not a list")
        return value

    # --- scene graph -----------------------------------------------------------------------
    def _placed_meshes(self):
        """(node index, mesh index, (4, 4) world transform) for every node of the default scene
        with a mesh (node -1: a bare mesh of a file without nodes)."""
        nodes = self._list(self.doc, "nodes", "the document")
        if self.doc.get("scenes"):
            scene = self._item("scenes", self.doc.get("scene", 0), "the document's default scene")
            roots = self._list(scene, "nodes", f"scene {self.doc.get('scene', 0)}")
        else:  # no scene: every node that is nobody's child, or the bare meshes
            if not nodes:
                yield from ((-1, i, np.eye(4)) for i in range(len(self._list(self.doc, "meshes", "the document"))))
                return
            children = {c for i, n in enumerate(nodes) if isinstance(n, dict)
                        for c in self._list(n, "children", f"node {i}") if _is_int(c)}
            roots = [i for i in range(len(nodes)) if i not in children]
        # A stack popped from the end, children pushed in order: the order trimesh walks the tree
        # in, so that faces (and so charts and layouts) come in the order earlier versions gave.
        stack, seen = [(i, np.eye(4), "the scene") for i in roots], set()
        while stack:
            index, parent, where = stack.pop()
            node = self._item("nodes", index, where)
            if index in seen:  # a cycle would never end; glTF forbids them
                self._fail(f"node {index} appears twice in the scene graph")
            seen.add(index)
            with np.errstate(over="ignore", invalid="ignore"):
                world = parent @ self._node_matrix(index, node)
            if not np.isfinite(world).all():
                self._fail(f"node {index}: its transform, times its parents', overflows")
            if "mesh" in node:
                yield index, node["mesh"], world
            stack.extend((c, world, f"node {index}") for c in self._list(node, "children", f"node {index}"))

    def _node_matrix(self, index: int, node: dict) -> np.ndarray:
        """node_matrix, with its numbers checked: 16 (matrix) or 3 / 4 / 3 (TRS), all finite."""
        lengths = {"matrix": 16, "translation": 3, "rotation": 4, "scale": 3}
        for key, length in lengths.items():
            if key in node and not _finite_numbers(node[key], length):
                self._fail(f"node {index}: {key} {str(node[key])[:80]} is not {length} finite numbers")
        return node_matrix(node)

    # --- meshes ----------------------------------------------------------------------------
    def _mesh(self, index, where: str) -> list[tuple]:
        """Primitives of mesh `index` -> [(positions (V, 3), faces (F, 3) int64, uv (V, 2) v up or
        None, colors (V, 3) linear or None, material key)], decoded once for all its instances."""
        mesh = self._item("meshes", index, where)
        if index not in self._meshes:
            prims = self._list(mesh, "primitives", f"mesh {index}")
            self._meshes[index] = [p for p in (self._primitive(self._as_object(prim, f"mesh {index} primitive {k}"),
                                                               f"mesh {index} primitive {k}")
                                               for k, prim in enumerate(prims)) if p]
        return self._meshes[index]

    def _as_object(self, value, where: str) -> dict:
        if not isinstance(value, dict):
            self._fail(f"{where} is {_json_kind(value)}, not a JSON object")
        return value

    def _primitive(self, prim: dict, where: str):
        mode = self._int(prim, "mode", where, default=_TRIANGLES)
        attrs = self._as_object(prim.get("attributes", {}), f"{where} attributes")
        if mode not in (_TRIANGLES, _STRIP, _FAN) or "POSITION" not in attrs:
            return None
        extensions = self._as_object(prim.get("extensions", {}), f"{where} extensions")
        decoded = self._draco(prim, extensions, where) if "KHR_draco_mesh_compression" in extensions else {}
        position_use = f"POSITION of {where}"
        positions = self._accessor(attrs["POSITION"], decoded, position_use, _ATTRIBUTE_TYPES["POSITION"])
        positions = positions.astype(np.float64)
        if "indices" in prim:
            use = f"indices of {where}"
            indices = self._accessor(prim["indices"], decoded, use, ("SCALAR",), _INDEX_TYPES).astype(np.int64).ravel()
            outside = (indices < 0) | (indices >= len(positions))  # below 0 only from Draco
            if outside.any():
                self._fail(f"accessor {prim['indices']} ({use}): index {int(indices[outside][0])} out of range "
                           f"for {len(positions)} vertices")
        else:
            indices = np.arange(len(positions), dtype=np.int64)
        faces = triangles(mode, indices)
        used = np.unique(faces)
        bad = used[~np.isfinite(positions[used]).all(axis=1)]
        if len(bad):
            # Rejected, not repaired: a NaN position means a corrupt buffer or a broken exporter,
            # and dropping the faces around it would put a holed mesh into a data set unnoticed.
            self._fail(f"accessor {attrs['POSITION']} ({position_use}): {len(bad)} vertices used by faces are "
                       f"non-finite (NaN or infinite), the first is vertex {int(bad[0])}")
        key, (material, texinfo) = self._material_of(prim, where)
        uv = self._uv(attrs, decoded, texinfo, where, len(positions), faces, material.name)
        colors = None
        if "COLOR_0" in attrs:
            use = f"COLOR_0 of {where}"
            colors = self._accessor(attrs["COLOR_0"], decoded, use, _ATTRIBUTE_TYPES["COLOR_0"])
            colors = colors.astype(np.float64)[:, :3]
            self._same_count(attrs["COLOR_0"], use, colors, len(positions))
            colors, problem = clean_colors(colors)
            if problem:
                self.warnings.append(f"{self.path}: accessor {attrs['COLOR_0']} ({use}): {problem}")
        return positions, faces, uv, colors, key

    def _same_count(self, index: int, use: str, values: np.ndarray, vertices: int) -> None:
        if len(values) != vertices:
            self._fail(f"accessor {index} ({use}): {len(values)} values for {vertices} vertices")

    def _uv(self, attrs: dict, decoded: dict, texinfo: dict | None, where: str, vertices: int,
            faces: np.ndarray, material: str) -> np.ndarray | None:
        """The UV set the base-colour texture samples -> (V, 2) v up, texture transform applied,
        vertices with unusable UVs NaN (their faces get no UVs); None without that set."""
        uv_set, transform = self._texture_use(texinfo, material)
        name = f"TEXCOORD_{uv_set}"
        if name not in attrs:
            return None
        use = f"{name} of {where}"
        uv = self._accessor(attrs[name], decoded, use, _ATTRIBUTE_TYPES["TEXCOORD"]).astype(np.float64)[:, :2]
        self._same_count(attrs[name], use, uv, vertices)
        if transform is not None:
            with np.errstate(all="ignore"):  # NaN and huge UVs are caught just below
                uv = uv @ transform[:, :2].T + transform[:, 2]
        uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)  # glTF's v runs down; ours up
        uv, problem = clean_uv(uv, faces)
        if problem:
            self.warnings.append(f"{self.path}: accessor {attrs[name]} ({use}): {problem}")
        return uv

    def _texture_use(self, texinfo: dict | None, material: str) -> tuple[int, np.ndarray | None]:
        """A base-colour textureInfo -> (TEXCOORD set, (2, 3) transform or None). A set or
        transform that is not numbers falls back to set 0 / no transform, with a warning."""
        if texinfo is None:
            return 0, None
        try:
            uv_set, transform = texcoord_index(texinfo), texture_transform(texinfo)
        except (TypeError, ValueError, AttributeError):
            self.warnings.append(f"{self.path}: material {material}: its base-colour texCoord or "
                                 "KHR_texture_transform is not numbers; using TEXCOORD_0 untransformed")
            return 0, None
        if not np.isfinite(transform).all():
            self.warnings.append(f"{self.path}: material {material}: its KHR_texture_transform is not finite; "
                                 "using the UVs untransformed")
            transform = None
        return (uv_set, transform) if uv_set >= 0 else (0, transform)

    def _draco(self, prim: dict, extensions: dict, where: str) -> dict[int, np.ndarray]:
        """Decode a KHR_draco_mesh_compression primitive -> {accessor index: values}."""
        try:
            import DracoPy
        except ImportError:
            raise InputError(f"{self.path}: KHR_draco_mesh_compression needs DracoPy (pip install DracoPy)") from None
        ext = self._as_object(extensions["KHR_draco_mesh_compression"], f"{where} Draco extension")
        view = self._int(ext, "bufferView", f"{where} Draco extension")
        data = bytes(self._view(view, f"the Draco data of {where}"))
        try:
            mesh = DracoPy.decode(data)
        except Exception as e:  # DracoPy raises its own types for a corrupt stream
            raise InputError(f"{self.path}: {where}: cannot decode Draco data ({reason(e)})") from None
        by_id = {a["unique_id"]: np.asarray(a["data"]) for a in getattr(mesh, "attributes", [])}
        ids = self._as_object(ext.get("attributes", {}), f"{where} Draco attributes")
        out = {prim["attributes"][name]: by_id[uid].reshape(len(by_id[uid]), -1)
               for name, uid in ids.items() if name in prim["attributes"] and _is_int(uid) and uid in by_id}
        if "indices" in prim and getattr(mesh, "faces", None) is not None:
            out[prim["indices"]] = np.asarray(mesh.faces).reshape(-1, 1)
        return {k: v for k, v in out.items() if _is_int(k)}

    # --- binary data -----------------------------------------------------------------------
    def _buffer(self, index: int, where: str) -> bytes:
        buf = self._item("buffers", index, where)
        if index not in self._buffers:
            length = self._int(buf, "byteLength", f"buffer {index}", default=0)
            if "uri" in buf:
                data = self._uri(buf["uri"], f"buffer {index}")
            elif index == 0 and self.glb_bin is not None:
                data = self.glb_bin
            else:
                self._fail(f"buffer {index} has no data")
            if len(data) < length:
                self._fail(f"buffer {index} holds {len(data)} bytes, the file says {length}")
            self._buffers[index] = data
        return self._buffers[index]

    def _uri(self, uri, what: str) -> bytes:
        """A data: URI's bytes or a file's beside the document."""
        if not isinstance(uri, str):
            self._fail(f"{what}: uri {uri!r} is not a string")
        if uri.startswith("data:"):
            try:
                return base64.b64decode(uri.split(",", 1)[1], validate=True)
            except (IndexError, binascii.Error):
                self._fail(f"{what}: its data URI is not base64 data")
        file = self.path.parent / unquote(uri)
        if not file.is_file():
            self._fail(f"{what} file {uri} is missing")
        return file.read_bytes()

    def _view(self, index, where: str) -> memoryview:
        view = self._item("bufferViews", index, where)
        name = f"bufferView {index}"
        start = self._int(view, "byteOffset", name, default=0)
        length = self._int(view, "byteLength", name)
        buffer = self._int(view, "buffer", name)
        data = self._buffer(buffer, name)
        if start + length > len(data):
            self._fail(f"{name}: bytes {start}..{start + length} run past the end of buffer {buffer} "
                       f"({len(data)} bytes)")
        return memoryview(data)[start:start + length]

    def _elements(self, view_index, offset: int, count: int, width: int, dtype, where: str) -> np.ndarray:
        """(count, width) elements of `dtype` from a bufferView, at `offset` bytes, with its
        byteStride. The span is checked against the view's length before anything is copied,
        so a count of 2^31 costs nothing."""
        data = self._view(view_index, where)
        row = width * np.dtype(dtype).itemsize
        stride = self._int(self.doc["bufferViews"][view_index], "byteStride", f"bufferView {view_index}",
                           default=row, low=1)
        if stride < row:  # elements would overlap: no exporter writes that
            self._fail(f"{where}: bufferView {view_index} byteStride {stride} is smaller than an element "
                       f"({row} bytes)")
        end = offset + (count - 1) * stride + row if count else offset
        if end > len(data):
            self._fail(f"{where}: {count} elements of {row} bytes every {stride} from byteOffset {offset} "
                       f"need {end} bytes, bufferView {view_index} has {len(data)}")
        raw = np.frombuffer(data, np.uint8, count=end - offset, offset=offset) if count else np.zeros(0, np.uint8)
        rows = np.lib.stride_tricks.as_strided(raw, (count, row), (stride, 1)) if count else raw.reshape(0, row)
        return np.ascontiguousarray(rows).view(dtype).reshape(count, width)

    def _accessor(self, index, decoded: dict[int, np.ndarray], use: str, types: tuple[str, ...],
                  components: tuple[int, ...] | None = None) -> np.ndarray:
        """Accessor `index`, read as `use` (e.g. "POSITION of mesh 0 primitive 1"), of one of
        `types` (and `components`, when given) -> (count, width) array: Draco data, else its
        bufferView (zeros without one), sparse substitutions applied, `normalized` integers as
        float64. InputError naming the accessor and its use for anything that does not fit."""
        a = self._item("accessors", index, use)
        where = f"accessor {index} ({use})"
        kind, component = a.get("componentType"), a.get("type")
        if component not in types:
            self._fail(f"{where}: type {component!r}, want {' or '.join(types)}")
        if not _is_int(kind) or kind not in _DTYPES or (components is not None and kind not in components):
            allowed = components or sorted(_DTYPES)
            self._fail(f"{where}: componentType {kind!r}, want one of {', '.join(map(str, allowed))}")
        dtype, width, count = _DTYPES[kind], _WIDTHS[component], self._int(a, "count", where)
        if index in decoded:
            values = decoded[index]
            if values.shape[1] != width:
                self._fail(f"{where}: Draco data has {values.shape[1]} components, the accessor {width}")
        elif "bufferView" in a:
            offset = self._int(a, "byteOffset", where, default=0)
            values = self._elements(a["bufferView"], offset, count, width, dtype, where)
        elif count > 3 * self.max_faces:  # zeros of that size would be allocated from nothing
            self._fail(f"{where}: count {count:,} without a bufferView is over the limit of {3 * self.max_faces:,}")
        else:
            values = np.zeros((count, width), dtype)
        if a.get("sparse") is not None:
            values = self._sparse(self._as_object(a["sparse"], f"{where} sparse"), values, width, dtype, where)
        if a.get("normalized") and values.dtype.kind in "iu":
            values = normalize_integers(values)
        return values

    def _sparse(self, sparse: dict, values: np.ndarray, width: int, dtype, where: str) -> np.ndarray:
        """`values` (count, width) with an accessor's sparse substitutions applied."""
        n = self._int(sparse, "count", f"{where} sparse", low=1)
        ind = self._as_object(sparse.get("indices"), f"{where} sparse indices")
        val = self._as_object(sparse.get("values"), f"{where} sparse values")
        kind = ind.get("componentType")
        if kind not in _INDEX_TYPES:
            self._fail(f"{where}: sparse indices componentType {kind!r}, want one of "
                       f"{', '.join(map(str, _INDEX_TYPES))}")
        at = self._elements(ind.get("bufferView"), self._int(ind, "byteOffset", f"{where} sparse indices", default=0),
                            n, 1, _DTYPES[kind], f"{where} sparse indices").ravel().astype(np.int64)
        if at.max() >= len(values):
            self._fail(f"{where}: sparse index {int(at.max())} out of range for its {len(values)} elements")
        values = values.copy()
        offset = self._int(val, "byteOffset", f"{where} sparse values", default=0)
        values[at] = self._elements(val.get("bufferView"), offset, n, width, dtype, f"{where} sparse values")
        return values

    # --- materials and images (best effort: problems are warnings) ---------------------------
    def _material_of(self, prim: dict, where: str) -> tuple[int, tuple[Material, dict | None]]:
        """A primitive's material key (-1: glTF's default, white) and (Material, its base-colour
        textureInfo or None). A material that is not there is the default one, with a warning."""
        key = prim.get("material", -1)
        if key != -1:
            try:
                self._item("materials", key, where)
            except InputError as e:
                self.warnings.append(f"{e}; using white")
                key = -1
        return key, self._material(key)

    def _material(self, key: int) -> tuple[Material, dict | None]:
        """Material `key` (-1: glTF's default, white) -> (Material, its base-colour textureInfo or None)."""
        if key not in self._materials:
            m = self.doc["materials"][key] if key >= 0 else {"name": "default"}
            pbr = m.get("pbrMetallicRoughness")
            extensions = m.get("extensions") if isinstance(m.get("extensions"), dict) else {}
            sg = extensions.get("KHR_materials_pbrSpecularGlossiness")
            if pbr is None and isinstance(sg, dict):
                factor, info = sg.get("diffuseFactor", (1.0, 1.0, 1.0, 1.0)), sg.get("diffuseTexture")
            else:
                pbr = pbr if isinstance(pbr, dict) else {}
                factor, info = pbr.get("baseColorFactor", (1.0, 1.0, 1.0, 1.0)), pbr.get("baseColorTexture")
            name = m.get("name") if isinstance(m.get("name"), str) and m.get("name") else f"material_{key}"
            if not _finite_numbers(factor, 4):
                self.warnings.append(f"{self.path}: material {key} ({name}): base colour factor {str(factor)[:60]} "
                                     "is not 4 finite numbers; using white")
                factor = (1.0, 1.0, 1.0, 1.0)
            if info is not None and not isinstance(info, dict):
                self.warnings.append(f"{self.path}: material {key} ({name}): its base-colour texture is not a "
                                     "JSON object; using the flat colour")
                info = None
            texture = self._texture(info.get("index"), name) if info is not None else None
            self._materials[key] = (Material(name=name, texture=texture, factor=np.asarray(factor, np.float64)), info)
        return self._materials[key]

    def _texture(self, index, material: str) -> np.ndarray | None:
        """Texture `index` -> (H, W, 3) uint8 sRGB, or None with a warning (the factor alone is used)."""
        try:
            data, source, label = self._image_bytes(index, f"material {material}")
        except InputError as e:
            self.warnings.append(f"{e}; using the flat colour of material {material}")
            return None
        if data is None:
            return None
        try:
            return decode_rgb(data)
        except ValueError as e:
            self.warnings.append(f"{self.path}: image {source} ({label}) cannot be decoded ({e}); "
                                 f"using the flat colour of material {material}")
            return None

    def _image_bytes(self, index, where: str) -> tuple[bytes | None, int | None, str]:
        """Texture `index`'s image -> (its bytes, image index, mime type or uri); (None, None, "")
        with a warning where the texture names no image gimdiff reads."""
        tex = self._item("textures", index, where)
        ext = tex.get("extensions", {}) if isinstance(tex.get("extensions"), dict) else {}
        webp = ext.get("EXT_texture_webp")
        source = webp.get("source") if isinstance(webp, dict) else tex.get("source")
        if source is None:
            self.warnings.append(f"{self.path}: texture {index} of {where} has no image gimdiff can read "
                                 f"({', '.join(ext) or 'no source'}); using the flat colour")
            return None, None, ""
        image = self._item("images", source, f"texture {index}")
        label = str(image.get("mimeType", image.get("uri", "?")))[:60]
        if "bufferView" in image:
            return bytes(self._view(image["bufferView"], f"image {source}")), source, label
        if "uri" not in image:
            self._fail(f"image {source} has neither a bufferView nor a uri")
        return self._uri(image["uri"], f"image {source}"), source, label
