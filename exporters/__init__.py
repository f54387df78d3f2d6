"""Output writers: meshes to GLB or OBJ (and, later, bundles to ONNX). No torch at import time.

Each format module is a pure function returning bytes; `export_mesh` is the one place that
touches the disk, always through a temporary file and a rename.
"""

from __future__ import annotations

import os
from pathlib import Path

from exporters.atomic import atomic_write_bytes, atomic_write_files

MESH_SUFFIXES = (".glb", ".obj")


def export_mesh(mesh, path: str | os.PathLike) -> list[Path]:
    """Write a MeshParts to `path` (.glb, or .obj with its .mtl and .png beside it); returns the
    paths written, the main file last. Raises ValueError for an unknown suffix or an empty mesh."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".glb":
        from exporters.glb import glb_bytes

        return [atomic_write_bytes(path, glb_bytes(mesh))]
    if suffix == ".obj":
        from exporters.obj import obj_files

        files = obj_files(mesh, path.stem)
        main = f"{path.stem}.obj"  # written under the exact name asked for (OUT.OBJ stays OUT.OBJ)
        return atomic_write_files({(path if name == main else path.with_name(name)): data for name, data in files.items()})
    raise ValueError(f"{path}: unknown mesh format {path.suffix!r}, want one of {', '.join(MESH_SUFFIXES)}")


__all__ = ["MESH_SUFFIXES", "atomic_write_bytes", "atomic_write_files", "export_mesh"]
