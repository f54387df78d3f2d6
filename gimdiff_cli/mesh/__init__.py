"""GIM -> mesh parts: triangulation, parts, normals, texture preparation. numpy only."""

from gimdiff_cli.mesh.parts import MeshPart, MeshParts, label_mask_components
from gimdiff_cli.mesh.triangulate import extract_mesh, triangulate_gim

__all__ = ["MeshPart", "MeshParts", "extract_mesh", "label_mask_components", "triangulate_gim"]
