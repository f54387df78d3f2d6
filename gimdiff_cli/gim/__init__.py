"""Geometry images: the GeometryImage type, its .npz format, and coordinate transforms. numpy only."""

from gimdiff_cli.gim.coords import (
    cartesian_to_cylindrical,
    cylindrical_to_cartesian,
    from_model_space,
    normalize_to_unit_box,
    to_model_space,
)
from gimdiff_cli.gim.image import FORMAT_VERSION, GeometryImage, load_gim, save_gim

__all__ = [
    "FORMAT_VERSION",
    "GeometryImage",
    "cartesian_to_cylindrical",
    "cylindrical_to_cartesian",
    "from_model_space",
    "load_gim",
    "normalize_to_unit_box",
    "save_gim",
    "to_model_space",
]
