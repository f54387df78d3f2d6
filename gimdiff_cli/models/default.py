"""The embedded default model (docs/default-model.md): where it lives, and how a run becomes it.

    gimdiff_cli/assets/default_model/
      text_encoder/     the sentence encoder (all-MiniLM-L6-v2, int8 ONNX), shared by both forms
      torch/            a torch bundle: weights stored as float16 safetensors, loaded as float32
      onnx/             an ONNX bundle of the same weights: float16 initialisers, float32 arithmetic
      */model_card.json the model card of each form (gimdiff_cli/model_card.py): categories, colours,
      */model_card.npy  defaults, and the prompt check's caption prototypes

Both bundles name `../text_encoder` as their text_encoder and tokenizer components, so the
encoder (most of the size) is stored once. The two forms hold bit-identical weights (float16
values), so they generate the same objects up to float32 rounding.

    python -m gimdiff_cli.models.default RUN_DIR/model [--out gimdiff_cli/assets/default_model]
        [--data GIMS_DIR] [--synth-captions captions.jsonl] [--card-only | --defaults-only]

makes the folder from a trained torch bundle (`gimdiff train configs/default.yaml`). The card is made
from the data the run trained on (RUN_DIR/config.json's data.path, or --data) and, for categories and
colours, synth's captions.jsonl (default: default_data's layout, DATA/../synth/captions.jsonl).
`--card-only` rewrites only the cards of an existing folder, leaving its weights as they are;
`--defaults-only` (no RUN_DIR/model) changes only the generation defaults of both forms' indexes and
cards, for a sampling setting chosen after shipping.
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
from gimdiff_cli.jsonfile import read_json_object

ASSETS = Path(__file__).resolve().parent.parent / "assets" / "default_model"
SHARED_TEXT = "../text_encoder"
FORMS = ("torch", "onnx")
# What the model card says of the model (gimdiff_cli/model_card.py, docs/bundle.md).
NAME = "gimdiff default model"
DESCRIPTION = ("A small text-to-3D model trained from scratch on this project's procedural objects "
               "(gimdiff synth): it knows the categories below, in the colours below, and little else.")
DOCUMENTATION = "docs/default-model.md (what it is, how it was made, how well it does)"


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
         defaults: dict | None = None, data: str | os.PathLike | None = None,
         records: str | os.PathLike | None = None) -> Path:
    """A trained torch bundle (with a sentence-onnx text encoder) -> the default-model folder, with
    a model card in each form. `defaults` overrides the bundle's generation defaults (steps,
    guidance, ...), as measured by benchmarks/eval_default.py; `data` and `records` are the card's
    sources (`training_objects`; default: the run's data folder and default_data's layout)."""
    import torch

    from exporters.onnx import export_onnx, store_initializers_fp16
    from gimdiff_cli.bundle_index import bundle_settings
    from gimdiff_cli.models.bundle import load_bundle, save_bundle
    from gimdiff_cli.text.encoders import SentenceText

    data = data or run_data(trained)
    objects = training_objects(data, records)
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
        write_cards(tmp, objects, progress, data)
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def set_defaults(out: str | os.PathLike, defaults: dict) -> list[Path]:
    """Change the generation defaults of each form of the default-model folder `out`, in its index
    and its model card, and nothing else -> the indexes written. Each form's two files are written
    together (atomic_write_files)."""
    from exporters.atomic import atomic_write_files
    from gimdiff_cli.bundle_index import INDEX
    from gimdiff_cli.model_card import INDEX_KEY

    written = []
    for form in FORMS:
        bundle = Path(out) / form
        index = read_json_object(bundle / INDEX)
        index["defaults"] = dict(sorted({**index.get("defaults", {}), **defaults}.items()))
        files = {bundle / INDEX: json.dumps(index, indent=2, sort_keys=True).encode()}
        if index.get(INDEX_KEY):
            card_path = bundle / str(index[INDEX_KEY])
            card = read_json_object(card_path)
            files[card_path] = (json.dumps({**card, "defaults": index["defaults"]}, indent=2) + "\n").encode()
        atomic_write_files(files)
        written.append(bundle / INDEX)
    return written


def run_data(trained: str | os.PathLike) -> Path:
    """The data folder the run that wrote `trained` (RUN_DIR/model) trained on: RUN_DIR/config.json's
    data.path."""
    config = Path(trained).parent / "config.json"
    path = read_json_object(config, missing="missing (pass --data: the `gimdiff convert` folder the model "
                                            "was trained on)").get("data", {}).get("path")
    if not isinstance(path, str):
        raise InputError(f"{config}: no data.path (pass --data)")
    return Path(path)


def training_objects(data: str | os.PathLike, records: str | os.PathLike | None = None) -> list:
    """The objects of a `gimdiff convert` folder (its ok rows and captions, as training reads them)
    -> model_card.TrainingObject list, with category and colour from synth's captions.jsonl
    `records` (default: DATA/../synth/captions.jsonl when it exists, default_data's layout)."""
    from gimdiff_cli.model_card import TrainingObject
    from gimdiff_cli.train.data import read_items

    data = Path(data)
    default = data.parent / "synth" / "captions.jsonl"
    looks = synth_looks(Path(records)) if records else synth_looks(default) if default.is_file() else {}
    return [TrainingObject(item.path.stem, item.captions, *looks.get(item.path.stem, (None, None)))
            for item in read_items(data)]


def synth_looks(path: Path) -> dict[str, tuple[str, str]]:
    """synth's captions.jsonl -> object id -> (category, colour)."""
    looks = {}
    for n, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        try:
            row = json.loads(line) if line.strip() else None
            if row is not None:
                looks[row["id"]] = (row["category"], row["colour"])
        except (json.JSONDecodeError, KeyError, TypeError):
            raise InputError(f"{path}:{n}: not a synth record (want JSON with id, category, colour)") from None
    return looks


def write_cards(folder: str | os.PathLike, objects: list, progress=print,
                data: str | os.PathLike | None = None) -> list[Path]:
    """The model card of FOLDER's two forms (same card, from the torch index and the shared
    encoder; the prompt check calibrated on `objects`) -> the written model_card.json paths.
    `data`: the convert folder trained on; its slots.json, when it has one, goes with the cards
    (layout slots), else the cards say layout packed."""
    from gimdiff_cli.bundle_index import INDEX
    from gimdiff_cli.convert.slots import TEMPLATES
    from gimdiff_cli.model_card import calibrate_check, card_document, encoder_identity, sentence_embedder, write_card
    from gimdiff_cli.synth.categories import CATEGORIES
    from gimdiff_cli.synth.palette import COLOURS

    folder = Path(folder)
    text = folder / "text_encoder"
    card = card_document(objects, read_json_object(folder / "torch" / INDEX), NAME, DESCRIPTION, DOCUMENTATION,
                         COLOURS, CATEGORIES)
    check = calibrate_check(objects, sentence_embedder(text), encoder_identity(text))
    prototypes = None
    if check is not None:
        prototypes, card["prompt_check"] = check
        cal = card["prompt_check"]["calibration"]
        progress(f"model card: {len(objects)} objects, prompt check threshold {card['prompt_check']['threshold']} "
                 f"({cal['pass_rate']:.1%} of {cal['held_out_captions']} held-out captions pass)")
    templates = Path(data) / TEMPLATES if data is not None else None
    slots = templates.read_bytes() if templates is not None and templates.is_file() else None
    if slots is None:
        card["layout"] = {"kind": "packed"}
    return [write_card(folder / form, card, prototypes, slots) for form in FORMS]


def folder_size(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Make the embedded default model from a trained torch bundle.")
    ap.add_argument("trained", type=Path, nargs="?",
                    help="RUN_DIR/model of `gimdiff train configs/default.yaml` (not with --defaults-only)")
    ap.add_argument("--out", type=Path, default=ASSETS)
    ap.add_argument("--steps", type=int, help="default sampler steps of the shipped model")
    ap.add_argument("--guidance", type=float, help="default guidance scale of the shipped model")
    ap.add_argument("--geometry-guidance", type=float, help="default guidance scale of its geometry stream")
    ap.add_argument("--guidance-interval", metavar="LOW,HIGH",
                    help="default guidance interval (generate's --guidance-interval; 0,inf: every step)")
    ap.add_argument("--smooth", type=int, help="default within-chart smoothing iterations of generated GIMs")
    ap.add_argument("--smooth-radius", type=int, help="their default window half-size in pixels")
    ap.add_argument("--data", type=Path, help="the convert folder it was trained on (default: the run's data.path)")
    ap.add_argument("--synth-captions", type=Path, help="synth's captions.jsonl for the card's categories and "
                    "colours (default: DATA/../synth/captions.jsonl)")
    ap.add_argument("--card-only", action="store_true", help="rewrite only the model cards of --out")
    ap.add_argument("--defaults-only", action="store_true",
                    help="change only the generation defaults given (--steps, --guidance, ...) of --out")
    args = ap.parse_args(argv)
    if (args.trained is None) != args.defaults_only:
        ap.error("give RUN_DIR/model, or --defaults-only without it")
    if args.card_only:
        data = args.data or run_data(args.trained)
        for path in write_cards(args.out, training_objects(data, args.synth_captions), data=data):
            print(path)
        return
    defaults = {k: v for k, v in (("steps", args.steps), ("guidance", args.guidance),
                                  ("geometry_guidance", args.geometry_guidance), ("smooth", args.smooth),
                                  ("smooth_radius", args.smooth_radius))
                if v is not None}
    if args.guidance_interval is not None:
        from gimdiff_cli.generate import parse_guidance_interval

        defaults["guidance_interval"] = list(parse_guidance_interval(args.guidance_interval))
    if args.defaults_only:
        if not defaults:
            ap.error("--defaults-only: give the defaults to set (--steps, --guidance, ...)")
        for path in set_defaults(args.out, defaults):
            print(path)
        return
    out = ship(args.trained, args.out, defaults=defaults, data=args.data, records=args.synth_captions)
    for part in sorted(p for p in out.iterdir() if p.is_dir()):
        print(f"{part}: {folder_size(part) / 2**20:.1f} MiB")
    print(f"{out}: {folder_size(out) / 2**20:.1f} MiB in all")


if __name__ == "__main__":
    main()
