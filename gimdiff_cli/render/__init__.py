"""Pictures of meshes and GIMs, headless on a CPU: textured and clay renders, exploded views, and
the paper's figure row (albedo atlas | textured render | untextured render)."""

from gimdiff_cli.render.views import Soup, figure_row, render, soup_from_mesh_parts, soup_from_source

__all__ = ["Soup", "figure_row", "render", "soup_from_mesh_parts", "soup_from_source"]
