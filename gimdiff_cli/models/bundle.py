"""Bundles: a gimdiff model as a folder of components, in diffusers' spirit (docs/bundle.md).

    BUNDLE/
      gimdiff_bundle.json        the index: format version, backend, components, settings
      pair/                      config.json + model.safetensors   (CollaborativeUNet: base, geometry, exchange)
      albedo_vae/                config.json + model.safetensors   (the base's SD VAE)
      geometry_vae/              config.json + model.safetensors   (positions + mask: a VAE or the patch codec)
      text_encoder/              config.json + model.safetensors   (CLIP text model)
      tokenizer/                 vocab.json, merges.txt, tokenizer_config.json
      scheduler/                 scheduler_config.json

Loaded from a local path only, weights only from safetensors; a missing or mismatched file is
rejected with its name and the mismatch.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from exporters.atomic import replace_folder
from gimdiff_cli import __version__
from gimdiff_cli.bundle_index import COMPONENTS, FORMAT, FORMAT_VERSION, INDEX, read_index
from gimdiff_cli.errors import InputError


@dataclass(eq=False)
class TorchBundle:
    """A loaded torch bundle: the modules and the index's settings."""

    path: Path
    index: dict
    pair: object
    albedo_vae: object
    geometry_vae: object
    text: object
    scheduler_config: dict


def load_bundle(path: str | os.PathLike, device: str = "cpu", dtype=None) -> TorchBundle:
    """Load a torch bundle from a local folder onto `device` in `dtype` (default float32); the
    geometry VAE is always float32 (positions)."""
    import torch

    from gimdiff_cli.models.pair import CollaborativeUNet
    from gimdiff_cli.text.encoders import open_text_encoder
    from gimdiff_cli.models.weights import load_weights, read_config

    path = Path(path)
    index, comp = torch_components(path)
    dtype = dtype or torch.float32
    try:
        pair = CollaborativeUNet.from_config(read_config(comp["pair"]))
    except ValueError as e:
        raise InputError(f"{comp['pair'] / 'config.json'}: {e}") from None
    load_weights(pair, comp["pair"])
    vaes = [load_vae(comp, name, device, dtype) for name in ("albedo_vae", "geometry_vae")]
    text = open_text_encoder(comp["text_encoder"], comp["tokenizer"], device=device, dtype=dtype)
    sched_path = comp["scheduler"] / "scheduler_config.json"
    if not sched_path.is_file():
        raise InputError(f"{sched_path}: missing")
    return TorchBundle(path=path, index=index, pair=pair.to(device=device, dtype=dtype).eval(),
                       albedo_vae=vaes[0], geometry_vae=vaes[1], text=text,
                       scheduler_config=json.loads(sched_path.read_text()))


def torch_components(path: Path) -> tuple[dict, dict[str, Path]]:
    """A torch bundle's index and its component folders by name; InputError when one is not listed."""
    index = read_index(path)
    if index.get("backend", "torch") != "torch":
        raise InputError(f"{path / INDEX}: a {index.get('backend')} bundle, not a torch one")
    comp = {name: path / index["components"][name] for name in COMPONENTS if name in index["components"]}
    missing = [c for c in COMPONENTS if c not in comp]
    if missing:
        raise InputError(f"{path / INDEX}: components {', '.join(missing)} are not listed")
    return index, comp


def load_vae(components: dict[str, Path], name: str, device: str = "cpu", dtype=None):
    """One of a bundle's two image codecs ("albedo_vae" or "geometry_vae"), frozen, in eval mode,
    on `device`. The geometry codec stays float32 whatever `dtype`: bf16 rounds model-space
    positions by 1e-3 to 3e-3, up to a pixel spacing at 768 px."""
    import torch
    from diffusers import AutoencoderKL

    from gimdiff_cli.models.patch_codec import geometry_codec_from_config
    from gimdiff_cli.models.weights import load_weights, read_config

    config = read_config(components[name])
    vae = geometry_codec_from_config(config) if name == "geometry_vae" else AutoencoderKL.from_config(config)
    load_weights(vae, components[name])
    vae = vae.to(device=device)
    if dtype not in (None, torch.float32) and name == "albedo_vae":  # (diffusers warns on any .to(dtype))
        vae = vae.to(dtype=dtype)
    return vae.eval().requires_grad_(False)


def save_bundle(path: str | os.PathLike, *, pair, albedo_vae, geometry_vae, text_model, tokenizer_dir: Path | None,
                scheduler_config: dict, settings: dict) -> Path:
    """Write a torch bundle to `path` atomically (a temporary folder renamed into place; an
    existing bundle there is replaced only once the new one is complete).

    text_model: a transformers CLIP text model (saved as safetensors, its tokenizer files copied
    from `tokenizer_dir`), or a `models.text.SentenceText` (its folder copied as text_encoder/,
    which is the tokenizer component too; `tokenizer_dir` unused)."""
    from gimdiff_cli.text.encoders import SentenceText
    from gimdiff_cli.models.weights import save_weights

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        def component(name: str, config: dict, module) -> None:
            (tmp / name).mkdir()
            (tmp / name / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
            save_weights(module, tmp / name / "model.safetensors")

        component("pair", pair.config, pair)
        component("albedo_vae", _plain(albedo_vae.config), albedo_vae)
        component("geometry_vae", _plain(geometry_vae.config), geometry_vae)
        components = {c: c for c in COMPONENTS}
        if isinstance(text_model, SentenceText):
            shutil.copytree(text_model.folder, tmp / "text_encoder")
            components["tokenizer"] = "text_encoder"
        else:
            component("text_encoder", text_model.config.to_dict(), text_model)
            (tmp / "tokenizer").mkdir()
            for f in Path(tokenizer_dir).iterdir():
                if f.is_file() and f.suffix in (".json", ".txt"):
                    shutil.copy2(f, tmp / "tokenizer" / f.name)
        (tmp / "scheduler").mkdir()
        (tmp / "scheduler" / "scheduler_config.json").write_text(json.dumps(scheduler_config, indent=2, sort_keys=True))
        index = {"format": FORMAT, "format_version": FORMAT_VERSION, "backend": "torch",
                 "created_by": f"gimdiff {__version__}", "components": components, **settings}
        (tmp / INDEX).write_text(json.dumps(index, indent=2, sort_keys=True))
        replace_folder(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _plain(config) -> dict:
    """A diffusers FrozenDict as plain JSON (private keys such as _name_or_path dropped)."""
    return json.loads(json.dumps({k: v for k, v in dict(config).items() if not k.startswith("_")}, default=list))
