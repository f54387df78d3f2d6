"""The loaded mesh and what both readers (convert/gltf.py, convert/load.py's trimesh path) share:
the face-soup types, the limits, and the checks that keep bad data out of the later stages.
numpy only; pillow inside `decode_rgb`."""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass, field

import numpy as np

# Meshes beyond this are refused: rasterising, charting and welding hold a few arrays of this many
# corners, and no artist-made object worth a geometry image needs more (the GIM itself holds at
# most ~1.2M triangles at 768 px).
MAX_FACES = 2_000_000
# Texture coordinates beyond this (a million repeats of the texture) come only from corrupt data:
# charts.py welds UVs on a 2^-24 grid in int64, which overflows near 5e11, and one such corner
# would shrink the rest of its chart to nothing under the equal-area scaling.
MAX_UV = 1e6


@dataclass(frozen=True, eq=False)
class Material:
    """Base colour of a material: texture (H, W, 3) uint8 sRGB or None, times `factor` (4,)
    linear RGBA (glTF's baseColorFactor; the flat colour when there is no texture)."""

    name: str
    texture: np.ndarray | None
    factor: np.ndarray


@dataclass(frozen=True, eq=False)
class SourceMesh:
    """A mesh as faces with per-corner attributes, in the unit box.

    corners: (F, 3, 3) float64 positions; uv: (F, 3, 2) float64 texture coordinates (v up, as
    trimesh gives them; NaN for faces without any); material: (F,) int32 into `materials`;
    colors: (F, 3, 3) float32 linear RGB 0..1 vertex colours or None (1 for faces without); center,
    scale: the normalisation (unit box = (source - center) * scale); warnings: problems worth telling the user.
    """

    corners: np.ndarray
    uv: np.ndarray
    material: np.ndarray
    materials: list[Material]
    colors: np.ndarray | None
    center: np.ndarray
    scale: float
    warnings: list[str] = field(default_factory=list)

    @property
    def num_faces(self) -> int:
        return len(self.corners)


@dataclass(frozen=True, eq=False)
class Part:
    """One primitive placed in the scene, before normalisation: corners (F, 3, 3) float64 in the
    file's units after its node's transform (winding already reversed under a mirroring one);
    uv (F, 3, 2) float64 (v up; NaN without UVs); colors (F, 3, 3) float64 linear RGB 0..1 or
    None; material: index into the materials list it comes with."""

    corners: np.ndarray
    uv: np.ndarray
    colors: np.ndarray | None
    material: int

# 3D faces smaller than this (unit box, squared) are degenerate and dropped.
MIN_FACE_AREA = 1e-14


def clean_uv(uv: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, str | None]:
    """Per-vertex UVs (V, 2) used by `faces` (F, 3) -> (UVs with the unusable ones (non-finite, or
    beyond +-MAX_UV) set to NaN, so that their faces have none; what was wrong, or None)."""
    bad = ~(np.abs(uv) <= MAX_UV).all(axis=1)  # NaN compares False: caught with the huge ones
    hit = int(bad[faces].any(axis=1).sum()) if bad.any() else 0
    if not hit:
        return uv, None
    uv = uv.copy()
    uv[bad] = np.nan
    return uv, (f"{hit:,} faces have non-finite or absurd (beyond {MAX_UV:g}) texture coordinates; "
                "they are unwrapped as faces without UVs")


def clean_colors(colors: np.ndarray) -> tuple[np.ndarray, str | None]:
    """Vertex colours (V, 3) linear RGB -> (clipped to 0..1, non-finite ones white; what was wrong, or None)."""
    bad = ~np.isfinite(colors).all(axis=1)
    colors = np.clip(np.where(bad[:, None], 1.0, colors), 0.0, 1.0)
    return colors, (f"{int(bad.sum()):,} vertex colours are non-finite; they are white" if bad.any() else None)


def decode_rgb(image) -> np.ndarray:
    """Image bytes or a PIL image (maybe not decoded yet) -> (H, W, 3) uint8. ValueError naming
    the reason for anything pillow cannot decode, or an image over pillow's decompression-bomb
    limit (~89 Mpixel; a texture that size holds nothing a GIM could use)."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            if isinstance(image, (bytes, bytearray)):
                with Image.open(io.BytesIO(image)) as im:
                    rgb = np.asarray(im.convert("RGB"), dtype=np.uint8)
            else:
                rgb = np.asarray(image.convert("RGB"), dtype=np.uint8)
    except Image.UnidentifiedImageError:
        raise ValueError("not an image format pillow knows") from None  # its message holds an address
    except Exception as e:  # pillow raises many types for a corrupt or huge image
        raise ValueError(reason(e)) from None
    if rgb.ndim != 3 or 0 in rgb.shape:
        raise ValueError(f"an image of shape {rgb.shape}")
    return rgb


def reason(e: BaseException) -> str:
    """A foreign exception as "Type: message", one short line."""
    return one_line(f"{type(e).__name__}: {e}")


def one_line(text: str, limit: int = 200) -> str:
    """A foreign exception's message as one short line (the CLI prints errors as one line)."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def triangle_areas_3d(corners: np.ndarray) -> np.ndarray:
    """(F, 3, 3) -> (F,) triangle areas."""
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)
