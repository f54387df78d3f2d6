"""The GeometryImage type and its .npz file format (docs/format.md).

| key      | shape     | dtype   | meaning                                                     |
|----------|-----------|---------|-------------------------------------------------------------|
| `xyz`    | (H, W, 3) | float32 | object-space position of each pixel, Y up; finite in `mask` |
| `mask`   | (H, W)    | bool    | True where the pixel lies on the surface                    |
| `albedo` | (H, W, 3) | uint8   | sRGB base colour, pixel-aligned with `xyz`                  |
| `chart`  | (H, W)    | int32   | chart id >= 0 inside `mask`, -1 outside                     |
| `meta`   | ()        | str     | optional JSON object: source, resolution, normalisation ... |

These key names are the contract between convert, extract, `generate --save-gim` and training.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError

FORMAT_VERSION = 1
REQUIRED_KEYS = ("xyz", "mask", "albedo", "chart")


@dataclass(frozen=True, eq=False)
class GeometryImage:
    """A multi-chart geometry image; validated on construction (see the module table).

    xyz: (H, W, 3) float32 object space, Y up; mask: (H, W) bool; albedo: (H, W, 3) uint8 sRGB;
    chart: (H, W) int32, -1 outside the mask; meta: JSON-serialisable dict.
    """

    xyz: np.ndarray
    mask: np.ndarray
    albedo: np.ndarray
    chart: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate_gim_arrays(
            {"xyz": self.xyz, "mask": self.mask, "albedo": self.albedo, "chart": self.chart},
            source="geometry image",
        )

    @property
    def resolution(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return self.mask.shape

    @property
    def chart_ids(self) -> np.ndarray:
        """Sorted distinct chart ids present in the image."""
        return np.unique(self.chart[self.mask])

    @property
    def valid_pixels(self) -> int:
        return int(self.mask.sum())

    def bbox(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(min (3,), max (3,)) of the valid positions, or None when no pixel is valid."""
        if not self.mask.any():
            return None
        p = self.xyz[self.mask]
        return p.min(axis=0), p.max(axis=0)

    @classmethod
    def from_mask_components(
        cls, xyz: np.ndarray, mask: np.ndarray, albedo: np.ndarray, meta: dict | None = None
    ) -> "GeometryImage":
        """Build a GIM whose chart ids are the 4-connected components of the mask, as for
        generated GIMs, which carry no chart ids of their own."""
        from gimdiff_cli.mesh.parts import label_mask_components

        chart = label_mask_components(np.asarray(mask, dtype=bool))
        return cls(xyz=xyz, mask=mask, albedo=albedo, chart=chart, meta=dict(meta or {}))


def validate_gim_arrays(arrays: dict[str, np.ndarray], source: str) -> None:
    """Raise InputError naming `source`, the key and the problem unless the arrays form a GIM."""
    for key in REQUIRED_KEYS:
        if key not in arrays:
            raise InputError(f"{source}: missing array {key!r} (a GIM holds {', '.join(REQUIRED_KEYS)})")
    xyz, mask, albedo, chart = (arrays[k] for k in REQUIRED_KEYS)
    want = {
        "xyz": (xyz, 3, np.float32, "(H, W, 3) float32"),
        "mask": (mask, 2, np.bool_, "(H, W) bool"),
        "albedo": (albedo, 3, np.uint8, "(H, W, 3) uint8"),
        "chart": (chart, 2, np.int32, "(H, W) int32"),
    }
    for key, (arr, ndim, dtype, desc) in want.items():
        if not isinstance(arr, np.ndarray):
            raise InputError(f"{source}: {key} is a {type(arr).__name__}, want a {desc} array")
        if arr.ndim != ndim or (ndim == 3 and arr.shape[2] != 3):
            raise InputError(f"{source}: {key} has shape {arr.shape}, want {desc}")
        if arr.dtype != dtype:
            raise InputError(f"{source}: {key} has dtype {arr.dtype}, want {desc}")
    hw = mask.shape
    if hw[0] < 1 or hw[1] < 1:
        raise InputError(f"{source}: mask has shape {hw}, want at least 1x1 pixels")
    for key, arr in (("xyz", xyz), ("albedo", albedo), ("chart", chart)):
        if arr.shape[:2] != hw:
            raise InputError(f"{source}: {key} is {arr.shape[0]}x{arr.shape[1]} pixels but mask is {hw[0]}x{hw[1]}")
    bad = ~np.isfinite(xyz[mask]).all(axis=-1)
    if bad.any():
        i, j = np.argwhere(mask)[np.argmax(bad)]
        raise InputError(f"{source}: xyz has {int(bad.sum())} non-finite positions inside the mask (first at row {i}, column {j})")
    inside, outside = chart[mask], chart[~mask]
    if inside.size and inside.min() < 0:
        raise InputError(f"{source}: chart has {int((inside < 0).sum())} pixels inside the mask with a negative id")
    if outside.size and (outside != -1).any():
        raise InputError(f"{source}: chart has {int((outside != -1).sum())} pixels outside the mask with an id other than -1")


def gim_to_npz_bytes(gim: GeometryImage, compress: bool = True) -> bytes:
    """Serialise a GIM to the bytes of its .npz file (meta as a JSON string, no pickles)."""
    meta = {"format_version": FORMAT_VERSION, "resolution": list(gim.resolution), **gim.meta}
    buf = io.BytesIO()
    save = np.savez_compressed if compress else np.savez
    save(buf, xyz=gim.xyz, mask=gim.mask, albedo=gim.albedo, chart=gim.chart,
         meta=np.array(json.dumps(meta, sort_keys=True)))
    return buf.getvalue()


def save_gim(gim: GeometryImage, path: str | os.PathLike, compress: bool = True) -> Path:
    """Write a GIM to `path` (.npz) atomically; returns the path."""
    from exporters.atomic import atomic_write_bytes

    return atomic_write_bytes(path, gim_to_npz_bytes(gim, compress=compress))


def load_gim(path: str | os.PathLike) -> GeometryImage:
    """Read and validate a GIM .npz; every problem raises InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":  # an .npz is a zip archive; anything else np.load would take for a pickle
        raise InputError(f"{path}: not a readable .npz file (it is not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, EOFError, OSError) as e:
        raise InputError(f"{path}: not a readable .npz file ({e})") from None
    except ValueError as e:  # object arrays need pickle, which we never allow
        raise InputError(f"{path}: holds data that cannot be loaded safely ({e})") from None
    if not isinstance(arrays, dict) or not arrays:
        raise InputError(f"{path}: not a GIM .npz file (it holds no arrays)")
    meta = _parse_meta(arrays.pop("meta", None), path)
    validate_gim_arrays(arrays, source=str(path))
    return GeometryImage(xyz=arrays["xyz"], mask=arrays["mask"], albedo=arrays["albedo"],
                         chart=arrays["chart"], meta=meta)


def _parse_meta(raw: np.ndarray | None, path: Path) -> dict:
    if raw is None:
        return {}
    if raw.shape != () or raw.dtype.kind != "U":
        raise InputError(f"{path}: meta has shape {raw.shape} and dtype {raw.dtype}, want a JSON string")
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: meta is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: meta is a JSON {type(meta).__name__}, want an object")
    version = meta.get("format_version", FORMAT_VERSION)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise InputError(f"{path}: GIM format version {version!r} is newer than this gimdiff reads ({FORMAT_VERSION})")
    return meta
