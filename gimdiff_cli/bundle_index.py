"""The bundle index, `BUNDLE/gimdiff_bundle.json`: what both backends read before anything heavy
loads (docs/bundle.md). JSON only: no torch, no onnxruntime."""

from __future__ import annotations

import os
from pathlib import Path

from gimdiff_cli.errors import InputError
from gimdiff_cli.jsonfile import read_json_object

INDEX = "gimdiff_bundle.json"
FORMAT = "gimdiff-bundle"
FORMAT_VERSION = 1
COMPONENTS = ("pair", "albedo_vae", "geometry_vae", "text_encoder", "tokenizer", "scheduler")


def read_index(path: str | os.PathLike) -> dict:
    """The bundle's index (no torch needed), validated: format, version, components present."""
    path = Path(path)
    index_path = path / INDEX
    if not path.is_dir():
        raise InputError(f"{path}: not a folder (a gimdiff bundle is a folder with {INDEX})")
    index = read_json_object(index_path, missing=f"missing (is {path} a gimdiff bundle?)")
    if index.get("format") != FORMAT:
        raise InputError(f"{index_path}: not a gimdiff bundle index (format {index.get('format')!r})")
    version = index.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise InputError(f"{index_path}: bundle format version {version!r} is newer than this gimdiff reads ({FORMAT_VERSION})")
    for name, folder in index.get("components", {}).items():
        if not (path / folder).is_dir():
            raise InputError(f"{path / folder}: missing (component {name!r} of {index_path})")
    return index


def bundle_settings(index: dict) -> dict:
    """An index without what each writer sets itself (format, version, backend, creator,
    component folders) or what describes only these weights (the model card, whose files a derived
    bundle does not copy): the settings a derived bundle carries over."""
    return {k: v for k, v in index.items()
            if k not in ("format", "format_version", "backend", "created_by", "components", "model_card")}
