"""Safe weight files: safetensors only (never a pickle), checked key by key against the model.

A component folder holds `config.json` and one weight file: `model.safetensors` (gimdiff's own),
`diffusion_pytorch_model.safetensors` (diffusers), either possibly sharded with a
`*.safetensors.index.json`, or an `.fp16.safetensors` variant. `.bin`/`.ckpt`/`.pt` files are
pickles and are refused: they can run code when loaded.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from gimdiff_cli.errors import InputError
from gimdiff_cli.jsonfile import read_json_object

WEIGHT_NAMES = ("model.safetensors", "diffusion_pytorch_model.safetensors")
PICKLE_SUFFIXES = (".bin", ".ckpt", ".pt", ".pth", ".pkl")


def read_config(folder: Path) -> dict:
    """A component folder's config.json."""
    return read_json_object(Path(folder) / "config.json")


def weight_files(folder: Path) -> list[Path]:
    """The safetensors files of a component folder (several when sharded)."""
    folder = Path(folder)
    for name in WEIGHT_NAMES:
        for candidate in (name, name.replace(".safetensors", ".fp16.safetensors")):
            if (folder / candidate).is_file():
                return [folder / candidate]
            index = folder / f"{candidate}.index.json"
            if index.is_file():
                try:
                    shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
                except (json.JSONDecodeError, KeyError, TypeError) as e:
                    raise InputError(f"{index}: not a safetensors shard index ({e})") from None
                missing = [s for s in shards if not (folder / s).is_file()]
                if missing:
                    raise InputError(f"{folder / missing[0]}: missing (named by {index.name})")
                return [folder / s for s in shards]
    pickles = sorted(p.name for p in folder.glob("*") if p.suffix in PICKLE_SUFFIXES)
    if pickles:
        raise InputError(f"{folder}: only pickle weights ({', '.join(pickles)}); gimdiff loads safetensors only "
                         "(convert them with diffusers' save_pretrained(safe_serialization=True))")
    raise InputError(f"{folder / WEIGHT_NAMES[0]}: missing")


def load_weights(module: torch.nn.Module, folder: Path) -> None:
    """Load a component folder's safetensors into `module`, or raise InputError naming the file
    and the first missing, unexpected or mis-shaped tensors."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    files = weight_files(folder)
    state: dict[str, torch.Tensor] = {}
    for path in files:
        try:
            state.update(load_file(str(path)))
        except (SafetensorError, OSError) as e:
            raise InputError(f"{path}: not a readable safetensors file ({e})") from None
    want = module.state_dict()
    missing, unexpected = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    if missing or unexpected:
        parts = [f"{len(missing)} tensors missing (e.g. {', '.join(missing[:3])})"] if missing else []
        parts += [f"{len(unexpected)} unexpected (e.g. {', '.join(unexpected[:3])})"] if unexpected else []
        raise InputError(f"{files[0]}: does not match {Path(folder) / 'config.json'}: {'; '.join(parts)}")
    for key, value in want.items():
        if tuple(state[key].shape) != tuple(value.shape):
            raise InputError(f"{files[0]}: {key} has shape {tuple(state[key].shape)}, the config wants {tuple(value.shape)}")
    module.load_state_dict({k: state[k].to(v.dtype) for k, v in want.items()})


def save_weights(module: torch.nn.Module, path: Path) -> None:
    """Write a module's state dict as safetensors (contiguous CPU copies; shared tensors duplicated)."""
    from safetensors.torch import save_file

    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in module.state_dict().items()}
    save_file(state, str(path), metadata={"format": "pt"})
