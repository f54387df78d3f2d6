"""How alike a category's layouts are, packed atlas against slot layout (convert/slots.py).

    python benchmarks/slot_layouts.py runs/default/gims runs/default/gims_slots [MORE_FOLDERS ...]
        [--picture OUT.png --synth runs/default/synth]

Each folder is a GIM batch folder of the same objects (default_data.py: the packed atlases in
runs/default/gims, the slot layouts in runs/default/gims_slots); the category is the file name's
prefix (chair_0007.npz). Per category and folder it prints the mean mask IoU of any two objects,
the median over objects of the IoU with its nearest twin, and the share of the image inside the
mask (fill). `--picture` draws, for objects 3 and 7 of each category, the source mesh and then each
folder's GIM extracted as `gimdiff generate` extracts (clay), and the last folder's textured.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402

PICTURE_OBJECTS = (3, 7)


def layout_statistics(folder: Path) -> dict[str, tuple[float, float, float]]:
    """category -> (mean pairwise mask IoU, median nearest-twin IoU, mean fill) of a GIM folder."""
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.train.default_data import category_of

    masks = defaultdict(list)
    for path in sorted(folder.glob("*.npz")):
        masks[category_of(path.name)].append(load_gim(path).mask.reshape(-1).astype(np.float64))
    out = {}
    for c, ms in sorted(masks.items()):
        m = np.stack(ms)
        inter = m @ m.T
        area = m.sum(1)
        iou = inter / np.maximum(area[:, None] + area[None, :] - inter, 1.0)
        np.fill_diagonal(iou, np.nan)
        out[c] = (float(np.nanmean(iou)), float(np.nanmedian(np.nanmax(iou, axis=1))), float(m.mean()))
    return out


def picture(folders: list[Path], synth: Path, categories: list[str], size: int = 128) -> np.ndarray:
    """Rows of categories: per object, source mesh | each folder's clay | the last folder textured."""
    from gimdiff_cli.api import model_smoothing
    from gimdiff_cli.bundle_index import INDEX
    from gimdiff_cli.convert.load import load_mesh
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.jsonfile import read_json_object
    from gimdiff_cli.mesh import extract_mesh
    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.render import render, soup_from_mesh_parts, soup_from_source
    from shape_quality import DEFAULT_EXTRACT  # noqa: E402 (a sibling script: benchmarks/ is on sys.path)

    # As shape_quality extracts the default model's samples: generate's mesh options, its smoothing.
    settings = {**DEFAULT_EXTRACT, **model_smoothing(read_json_object(default_model() / INDEX).get("defaults", {}))}
    rows = []
    for c in categories:
        panels = []
        for k in PICTURE_OBJECTS:
            name = f"{c}_{k:04d}"
            panels.append(render(soup_from_source(load_mesh(synth / f"{name}.glb")), size, textured=False))
            for folder in folders:
                mesh = extract_mesh(load_gim(folder / f"{name}.npz"), **settings)
                panels.append(render(soup_from_mesh_parts(mesh), size, textured=False))
            panels.append(render(soup_from_mesh_parts(mesh), size, textured=True))
            panels.append(np.full((size, 8, 3), 255, np.uint8))
        rows.append(np.concatenate(panels, axis=1))
    return np.concatenate(rows, axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", type=Path, nargs="+")
    ap.add_argument("--picture", type=Path)
    ap.add_argument("--synth", type=Path, default=Path("runs/default/synth"), help="the source meshes (--picture)")
    args = ap.parse_args()

    stats = [layout_statistics(f) for f in args.folders]
    categories = sorted(stats[0])
    header = ["category"] + [f"{what}, {f.name}" for what in ("mean IoU", "nearest twin", "fill") for f in args.folders]
    rows = [[c] + [f"{s[c][i]:.2f}" if i < 2 else f"{100 * s[c][i]:.0f} %" for i in range(3) for s in stats]
            for c in categories]
    rows.append(["**mean**"] + [f"{np.mean([s[c][i] for c in categories]):.2f}" if i < 2
                                else f"{100 * np.mean([s[c][i] for c in categories]):.0f} %" for i in range(3) for s in stats])
    print(f"machine: {machine()}\n\n{table(header, rows)}")
    if args.picture:
        from exporters import atomic_write_bytes
        from exporters.png import png_bytes

        atomic_write_bytes(args.picture, png_bytes(picture(args.folders, args.synth, categories)))
        print(f"\npicture: {args.picture} (per object: mesh, then {', '.join(f.name for f in args.folders)} clay, "
              f"{args.folders[-1].name} textured)")


if __name__ == "__main__":
    main()
