"""Textured multi-part meshes: what extraction produces and what the exporters write.

| field        | shape   | dtype   | meaning                                                       |
|--------------|---------|---------|---------------------------------------------------------------|
| `vertices`   | (V, 3)  | float32 | object-space positions, Y up                                  |
| `faces`      | (F, 3)  | int32   | vertex indices into this part, counter-clockwise from outside |
| `uv`         | (V, 2)  | float32 | texture coordinates, origin at the image's bottom-left (OBJ)  |
| `normals`    | (V, 3)  | float32 | unit vertex normals, or None until computed                   |
| `texture`    | (H, W, 3) | uint8 | the albedo atlas all parts share (on MeshParts), or None      |
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True, eq=False)
class MeshPart:
    """One part (one chart of a GIM) of a textured mesh; arrays as in the module table."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    chart_id: int | None = None

    def __post_init__(self) -> None:
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"part {self.name}: vertices have shape {v.shape}, want (V, 3)")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"part {self.name}: faces have shape {f.shape}, want (F, 3)")
        for key in ("uv", "normals"):
            a = getattr(self, key)
            if a is not None and a.shape != (len(v), 2 if key == "uv" else 3):
                raise ValueError(f"part {self.name}: {key} have shape {a.shape}, want ({len(v)}, {2 if key == 'uv' else 3})")

    def with_normals(self, crease_angle: float | None = None) -> "MeshPart":
        """This part with smooth, area-weighted unit vertex normals filled in; with `crease_angle`
        (degrees), corners more than that from the smooth normal get their own vertex and the
        face's normal, so hard edges stay hard (mesh/normals.py split_creases)."""
        from gimdiff_cli.mesh.normals import split_creases, vertex_normals

        if self.normals is not None:
            return self
        normals = vertex_normals(self.vertices, self.faces)
        if crease_angle is None:
            return replace(self, normals=normals)
        faces, source, normals = split_creases(self.vertices, self.faces, normals, crease_angle)
        return replace(self, vertices=self.vertices[source], faces=faces, normals=normals,
                       uv=None if self.uv is None else self.uv[source])


@dataclass(frozen=True, eq=False)
class MeshParts:
    """The parts of one object and the texture they share."""

    parts: list[MeshPart] = field(default_factory=list)
    texture: np.ndarray | None = None

    @property
    def num_faces(self) -> int:
        return sum(len(p.faces) for p in self.parts)

    @property
    def num_vertices(self) -> int:
        return sum(len(p.vertices) for p in self.parts)

    def with_normals(self, crease_angle: float | None = None) -> "MeshParts":
        return replace(self, parts=[p.with_normals(crease_angle) for p in self.parts])

    def merged(self, name: str = "mesh") -> "MeshParts":
        """All parts concatenated into one (indices offset; UVs and normals kept where every part has them)."""
        if len(self.parts) <= 1:
            return self
        offsets = np.cumsum([0] + [len(p.vertices) for p in self.parts[:-1]])
        part = MeshPart(
            name=name,
            vertices=np.concatenate([p.vertices for p in self.parts]),
            faces=np.concatenate([p.faces + np.int32(o) for p, o in zip(self.parts, offsets)]),
            uv=self._concat("uv"),
            normals=self._concat("normals"),
        )
        return replace(self, parts=[part])

    def _concat(self, key: str) -> np.ndarray | None:
        arrays = [getattr(p, key) for p in self.parts]
        return None if any(a is None for a in arrays) else np.concatenate(arrays)


def label_mask_components(mask: np.ndarray) -> np.ndarray:
    """mask: (H, W) bool -> (H, W) int32 ids of 4-connected components, 0.. in raster order, -1 outside.

    4-connectivity matches triangulation: a triangle only ever joins pixels that are 4-connected
    through its own 2x2 block, so two components never share a triangle.
    """
    from gimdiff_cli.mesh.labels import label_components

    return label_components(mask)
