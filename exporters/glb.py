"""Binary glTF 2.0 (GLB) writer: one node and one mesh per part, one shared albedo texture.

The albedo goes in as the base colour of a metallic-roughness material with metallic 0 and
roughness 1: the atlas holds surface colour, no lighting, so it must not look like polished
metal or plastic. Charts are open surfaces whose back sides show through the cracks between
them, so the material is double-sided. Output passes the Khronos glTF validator with no errors
(tests/test_exporters.py runs it).
"""

from __future__ import annotations

import json
import struct

import numpy as np

from gimdiff_cli import __version__
from gimdiff_cli.mesh.parts import MeshParts
from exporters.png import png_bytes

_FLOAT, _UINT32 = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071


class _Buffer:
    """The GLB's binary chunk and the bufferViews / accessors that point into it."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.size) % 4  # every view starts 4-byte aligned, as float and uint32 need
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.chunks.append(data)
        self.size += len(data)
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int, bounds: bool = False) -> int:
        comp = _UINT32 if array.dtype.kind in "iu" else _FLOAT
        data = np.ascontiguousarray(array, dtype=np.uint32 if comp == _UINT32 else np.float32)
        acc = {"bufferView": self.view(data.tobytes(), target), "componentType": comp,
               "count": len(data), "type": kind}
        if bounds:  # required for POSITION; floats from float32 round-trip exactly through JSON
            acc["min"] = [float(x) for x in data.min(axis=0)]
            acc["max"] = [float(x) for x in data.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def glb_bytes(mesh: MeshParts) -> bytes:
    """The bytes of a GLB file for `mesh` (parts must be non-empty; normals are written where present)."""
    if not mesh.parts:
        raise ValueError("mesh has no parts to export")
    buf = _Buffer()
    material: dict = {"name": "albedo", "doubleSided": True,
                      "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0}}
    gltf: dict = {"asset": {"version": "2.0", "generator": f"gimdiff {__version__}"}}
    textured = mesh.texture is not None and all(p.uv is not None for p in mesh.parts)
    meshes, nodes = [], []
    for part in mesh.parts:
        attributes = {"POSITION": buf.accessor(part.vertices, "VEC3", _ARRAY_BUFFER, bounds=True)}
        if part.normals is not None:
            attributes["NORMAL"] = buf.accessor(part.normals, "VEC3", _ARRAY_BUFFER)
        if textured:
            # glTF puts the texture origin at the image's top-left; MeshPart.uv has it bottom-left.
            uv = np.column_stack([part.uv[:, 0], 1.0 - part.uv[:, 1]])
            attributes["TEXCOORD_0"] = buf.accessor(uv, "VEC2", _ARRAY_BUFFER)
        indices = buf.accessor(part.faces.ravel(), "SCALAR", _ELEMENT_ARRAY_BUFFER)
        meshes.append({"name": part.name, "primitives": [
            {"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]})
        nodes.append({"name": part.name, "mesh": len(meshes) - 1})
    if textured:
        image = buf.view(png_bytes(mesh.texture))
        gltf["images"] = [{"bufferView": image, "mimeType": "image/png", "name": "albedo"}]
        gltf["samplers"] = [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR,
                             "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}]
        gltf["textures"] = [{"sampler": 0, "source": 0}]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0, "texCoord": 0}
    gltf.update({
        "scene": 0,
        "scenes": [{"name": "gimdiff", "nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": [material],
        "accessors": buf.accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": buf.size}],
    })
    return _pack_glb(json.dumps(gltf, separators=(",", ":")).encode(), b"".join(buf.chunks))


def _pack_glb(json_chunk: bytes, bin_chunk: bytes) -> bytes:
    json_chunk += b" " * ((-len(json_chunk)) % 4)  # the spec pads JSON with spaces, BIN with zeros
    bin_chunk += b"\0" * ((-len(bin_chunk)) % 4)
    total = 12 + 8 + len(json_chunk) + 8 + len(bin_chunk)
    return b"".join([
        struct.pack("<4sII", b"glTF", 2, total),
        struct.pack("<I4s", len(json_chunk), b"JSON"), json_chunk,
        struct.pack("<I4s", len(bin_chunk), b"BIN\0"), bin_chunk,
    ])
