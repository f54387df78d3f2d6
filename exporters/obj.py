"""Wavefront OBJ + MTL + PNG writer: one `o`/`g` group per part, one shared albedo material.

File names derive from the OBJ's own stem (`chair.obj`, `chair.mtl`, `chair.png`), so several OBJs
in one folder never overwrite each other's material or texture. The material's Kd is white: the
texture carries the colour, and viewers multiply map_Kd by Kd.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli import __version__
from gimdiff_cli.mesh.parts import MeshParts
from exporters.png import png_bytes

MATERIAL = "albedo"


def obj_files(mesh: MeshParts, stem: str) -> dict[str, bytes]:
    """The files of an OBJ export, by name: `{stem}.mtl`, `{stem}.png` (when textured), and
    `{stem}.obj` last (it names the others, so it is renamed into place last)."""
    if not mesh.parts:
        raise ValueError("mesh has no parts to export")
    textured = mesh.texture is not None and all(p.uv is not None for p in mesh.parts)
    files: dict[str, bytes] = {}
    mtl = [f"# gimdiff {__version__}", f"newmtl {MATERIAL}", "Ka 0 0 0", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1"]
    if textured:
        files[f"{stem}.png"] = png_bytes(mesh.texture)
        mtl.append(f"map_Kd {stem}.png")
    files = {f"{stem}.mtl": ("\n".join(mtl) + "\n").encode(), **files}
    files[f"{stem}.obj"] = _obj_text(mesh, f"{stem}.mtl", textured).encode()
    return files


def _obj_text(mesh: MeshParts, mtl_name: str, textured: bool) -> str:
    out = [f"# gimdiff {__version__}: {len(mesh.parts)} parts, {mesh.num_faces} faces\n", f"mtllib {mtl_name}\n"]
    base = 1  # OBJ indices are 1-based and global over the file
    for part in mesh.parts:
        normals = part.normals is not None
        out.append(f"o {part.name}\ng {part.name}\nusemtl {MATERIAL}\n")
        # %.9g round-trips float32 exactly, so positions and UVs survive the text format bit for bit.
        out.append(_rows("v %.9g %.9g %.9g\n", part.vertices))
        if textured:
            out.append(_rows("vt %.9g %.9g\n", part.uv))
        if normals:
            out.append(_rows("vn %.6g %.6g %.6g\n", part.normals))
        refs = {(True, True): "%d/%d/%d", (True, False): "%d/%d", (False, True): "%d//%d", (False, False): "%d"}
        ref = refs[(textured, normals)]
        per_corner = 1 + textured + normals
        idx = np.repeat(part.faces.astype(np.int64) + base, per_corner, axis=1)
        out.append(_rows("f " + " ".join([ref] * 3) + "\n", idx))
        base += len(part.vertices)
    return "".join(out)


def _rows(line_format: str, array: np.ndarray) -> str:
    """Format every row of a 2D array with `line_format` in one C-level string operation."""
    if len(array) == 0:
        return ""
    values = array.tolist() if array.dtype.kind in "iu" else array.astype(np.float64).tolist()
    return (line_format * len(array)) % tuple(v for row in values for v in row)
