"""The embedded default model (docs/default-model.md): where it lives, and how a run becomes it.

    gimdiff_cli/assets/default_model/
      text_encoder/     the sentence encoder (all-MiniLM-L6-v2, int8 ONNX), shared by both forms
      torch/            a torch bundle: weights stored as float16 safetensors, loaded as float32
      onnx/             an ONNX bundle of the same weights: float16 initialisers, float32 arithmetic

Both bundles name `../text_encoder` as their text_encoder and tokenizer components, so the
encoder (most of the size) is stored once. The two forms hold bit-identical weights (float16
values), so they generate the same objects up to float32 rounding.

    python -m gimdiff_cli.models.default RUN_DIR/model [--out gimdiff_cli/assets/default_model]

makes the folder from a trained torch bundle (`gimdiff train configs/default.yaml`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path

from exporters.atomic import replace_folder
from gimdiff_cli.errors import InputError

ASSETS = Path(__file__).resolve().parent.parent / "assets" / "default_model"
SHARED_TEXT = "../text_encoder"


def default_model(backend: str = "auto", root: Path = ASSETS) -> Path:
    """The shipped bundle for `backend`: the ONNX form for auto and onnx (faster on a CPU, no
    torch needed), the torch form for torch."""
    path = Path(root) / ("torch" if backend == "torch" else "onnx")
    if not (path / "gimdiff_bundle.json").is_file():
        raise InputError(f"{path}: the embedded default model is missing from this installation "
                         "(reinstall gimdiff, or pass --model BUNDLE)")
    return path


def _share_text_encoder(bundle: Path, shared: Path) -> None:
    """Point the bundle's text components at `shared` (../text_encoder) and drop its own copy."""
    index_path = bundle / "gimdiff_bundle.json"
    index = json.loads(index_path.read_text())
    own = bundle / index["components"]["text_encoder"]
    if not shared.exists():
        shutil.move(str(own), shared)
    elif own.resolve() != shared.resolve():
        shutil.rmtree(own)
    index["components"].update(text_encoder=SHARED_TEXT, tokenizer=SHARED_TEXT)
    index_path.write_text(json.dumps(index, indent=2, sort_keys=True))


def ship(trained: str | os.PathLike, out: str | os.PathLike = ASSETS, progress=print,
         defaults: dict | None = None) -> Path:
    """A trained torch bundle (with a sentence-onnx text encoder) -> the default-model folder.
    `defaults` overrides the bundle's generation defaults (steps, guidance, ...), as measured by
    benchmarks/eval_default.py."""
    import torch

    from exporters.onnx import export_onnx, store_initializers_fp16
    from gimdiff_cli.bundle_index import bundle_settings
    from gimdiff_cli.models.bundle import load_bundle, save_bundle
    from gimdiff_cli.text.encoders import SentenceText

    src = load_bundle(trained)
    if not isinstance(src.text, SentenceText):
        raise InputError(f"{trained}: the default model needs the sentence encoder (a CLIP bundle would ship "
                         "a random or a gigabyte-sized text model)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for module in (src.pair, src.albedo_vae, src.geometry_vae):
            module.to(torch.float16)  # stored as float16; both forms load these exact values as float32
        settings = bundle_settings(src.index)
        settings["defaults"] = {**settings.get("defaults", {}), **(defaults or {})}
        save_bundle(tmp / "torch", pair=src.pair, albedo_vae=src.albedo_vae, geometry_vae=src.geometry_vae,
                    text_model=src.text, tokenizer_dir=None, scheduler_config=src.scheduler_config,
                    settings={**settings, "weights_dtype": "float16"})
        _share_text_encoder(tmp / "torch", tmp / "text_encoder")
        export = export_onnx(tmp / "torch", tmp / "onnx", progress=progress)
        index = json.loads((tmp / "onnx" / "gimdiff_bundle.json").read_text())
        for name, graph in index["onnx"]["graphs"].items():
            saved = store_initializers_fp16(tmp / "onnx" / graph["file"])
            progress(f"{name}: float16 initialisers, {saved / 2**20:.1f} MiB saved")
        _share_text_encoder(tmp / "onnx", tmp / "text_encoder")
        index = json.loads((tmp / "onnx" / "gimdiff_bundle.json").read_text())
        index["onnx"]["tokenizer"] = "../text_encoder/tokenizer.json"
        index["onnx"]["weights_dtype"] = "float16"
        (tmp / "onnx" / "gimdiff_bundle.json").write_text(json.dumps(index, indent=2, sort_keys=True))
        progress(f"checks: {', '.join(f'{c.graph} {c.max_abs_error:.1e}' for c in export.checks)}")
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def folder_size(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Make the embedded default model from a trained torch bundle.")
    ap.add_argument("trained", type=Path, help="RUN_DIR/model of `gimdiff train configs/default.yaml`")
    ap.add_argument("--out", type=Path, default=ASSETS)
    ap.add_argument("--steps", type=int, help="default sampler steps of the shipped model")
    ap.add_argument("--guidance", type=float, help="default guidance scale of the shipped model")
    ap.add_argument("--geometry-guidance", type=float, help="default guidance scale of its geometry stream")
    ap.add_argument("--smooth", type=int, help="default within-chart smoothing iterations of generated GIMs")
    args = ap.parse_args(argv)
    defaults = {k: v for k, v in (("steps", args.steps), ("guidance", args.guidance),
                                  ("geometry_guidance", args.geometry_guidance), ("smooth", args.smooth))
                if v is not None}
    out = ship(args.trained, args.out, defaults=defaults)
    for part in sorted(p for p in out.iterdir() if p.is_dir()):
        print(f"{part}: {folder_size(part) / 2**20:.1f} MiB")
    print(f"{out}: {folder_size(out) / 2**20:.1f} MiB in all")


if __name__ == "__main__":
    main()
