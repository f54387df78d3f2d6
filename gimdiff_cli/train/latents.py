"""Precomputed latents: a converted data set encoded once by a bundle's frozen encoders.

At paper scale both VAE encoders would run on every training step (at 768 px about 5 TFLOP a
sample against some 17 for the pair's forward and backward), and every sample would cost a zip
decompress and float64 trigonometry in the loader. `gimdiff precompute BUNDLE DATA -o LATENTS`
does that work once; `data.latents` in a training config then makes base and pair stages at the
store's resolution read posteriors (and, optionally, text contexts) instead of GIMs: no image is
decoded and no encoder runs in the step.

A store is a folder:

| file                      | holds                                                                         |
|---------------------------|-------------------------------------------------------------------------------|
| `latents.json`            | format and version, resolution, rotations (degrees), chunk size, dtype, the objects' keys in order (GIM paths relative to the data folder), a fingerprint of each VAE, whether contexts are stored |
| `chunk_NNNNN.safetensors` | for each VAE `V`: `V.mean`, `V.std`, (n, R, C, h, w): n objects of the chunk, R rotations, the posterior before shift and scaling (exactly what `FrozenEncodings.posterior` returns); with contexts also `contexts` (K, L, D) and in the metadata the K captions (the chunk's captions and "") |

**Deterministic, shardable, resumable.** Object k lies in chunk k // chunk_size; chunk c belongs to
shard c mod N (`--shard I/N`, as `convert --shard`), and each chunk is encoded in fixed batches,
so its bytes do not depend on how many shards ran or in which order. A chunk file appears whole
or not at all (written to a temporary file and renamed); a second run skips the chunks that exist.

**Checked before use.** Training compares the store with the run: the same objects, the stage's
resolution, every configured rotation present, the same VAE weights (a fingerprint of their
tensors and configs, scaling factors aside: the store holds unscaled posteriors), and for stored
contexts the text encoder's context of "" within float tolerance. Anything else is an InputError
that names the store.

**Exact.** Stored in float32 (the default) and encoded one object at a time (`--batch-size 1`),
a run from a store reaches bit-for-bit the weights of a run with the in-memory caches, which hold
single-object encodings too (tests/test_train.py). Larger batches differ at the 1e-7 level (kernel
choice); `--dtype float16` halves the files at about 1e-3 relative error.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.train.config import ALBEDO_BACKGROUNDS

__all__ = ["INDEX", "LatentStore", "precompute", "store_key", "module_fingerprint"]

INDEX = "latents.json"
FORMAT, VERSION = "gimdiff-latents", 1
VAES = ("albedo_vae", "geometry_vae")
DTYPES = ("float32", "float16")
# Config keys left out of a VAE's fingerprint: measured after a VAE stage and applied after the
# posterior, which is what the store holds.
_UNFINGERPRINTED = {"scaling_factor", "shift_factor", "_name_or_path", "_diffusers_version", "_class_name"}
# How far the text encoder's context of "" may move (max abs) before stored contexts are refused:
# far above float32 noise across machines, far below any retrained or different encoder.
CONTEXT_TOLERANCE = 1e-3


def store_key(path: Path, folder: Path) -> str:
    """An object's key: its GIM path relative to the data folder, with forward slashes."""
    return Path(os.path.relpath(Path(path).resolve(), Path(folder).resolve())).as_posix()


def module_fingerprint(module) -> str:
    """A digest of a module's tensors and config (scaling factors aside): equal exactly when the
    module encodes alike."""
    import torch

    h = hashlib.sha256()
    config = {k: v for k, v in dict(getattr(module, "config", {})).items() if k not in _UNFINGERPRINTED}
    h.update(json.dumps(config, sort_keys=True, default=str).encode())
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


def _chunk_name(c: int) -> str:
    return f"chunk_{c:05d}.safetensors"


# -- writing ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PrecomputeSummary:
    """What one `precompute` call did: chunks written now, chunks found done, chunks of other shards."""

    out: Path
    written: int
    skipped: int
    others: int
    objects: int


def precompute(bundle: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike, *, resolution: int,
               rotations: tuple[int, ...] = (0,), contexts: bool = False, shard: tuple[int, int] = (0, 1),
               chunk_size: int = 256, batch_size: int = 8, device: str = "cpu", dtype: str = "float32",
               albedo_background: str = "black", progress=None) -> PrecomputeSummary:
    """Encode every object of the `convert` folder `data` with the torch `bundle`'s VAEs (and, with
    `contexts`, its text encoder) into the store `out` (module docstring).

    resolution: training size in pixels (GIMs of another size are resampled as training does);
    rotations: degrees, each of 0/90/180/270; shard: (I, N), this call encodes the chunks c with
    c mod N == I; albedo_background: "black" or "bleed", as the run's data.albedo_background;
    progress: called with (chunks done, chunks of this shard) after each chunk.
    """
    import torch
    from safetensors.torch import save

    from exporters import atomic_write_bytes
    from gimdiff_cli.models.bundle import load_vae, torch_components
    from gimdiff_cli.train.data import read_items, rotated, unrotated_arrays
    from gimdiff_cli.models.geometry_vae import vae_scale_factor

    rotations = tuple(int(r) for r in rotations)
    if not rotations or any(r not in (0, 90, 180, 270) for r in rotations) or len(set(rotations)) != len(rotations):
        raise InputError(f"rotations {list(rotations)}: want distinct values of 0, 90, 180, 270")
    if dtype not in DTYPES:
        raise InputError(f"dtype {dtype!r}: want {' or '.join(DTYPES)}")
    if albedo_background not in ALBEDO_BACKGROUNDS:
        raise InputError(f"albedo background {albedo_background!r}: want {' or '.join(ALBEDO_BACKGROUNDS)}")
    if chunk_size < 1 or batch_size < 1:
        raise InputError("chunk size and batch size must be at least 1")
    bundle, data, out = Path(bundle), Path(data), Path(out)
    items = read_items(data)
    index, comp = torch_components(bundle)
    vaes = {name: load_vae(comp, name, device) for name in VAES}
    for name, vae in vaes.items():
        f = vae_scale_factor(vae.config)
        if resolution % f:
            raise InputError(f"resolution {resolution} is not a multiple of the {name} factor {f}")
    text = None
    if contexts:
        from gimdiff_cli.text.encoders import open_text_encoder

        text = open_text_encoder(comp["text_encoder"], comp["tokenizer"], device=device, dtype=torch.float32)
    azimuth = index.get("geometry", {}).get("azimuth", "cossin")
    header = {"format": FORMAT, "version": VERSION, "resolution": int(resolution), "rotations": list(rotations),
              "chunk_size": int(chunk_size), "dtype": dtype, "contexts": bool(contexts), "azimuth": azimuth,
              "albedo_background": albedo_background,
              "bundle": str(bundle), "fingerprints": {name: module_fingerprint(v) for name, v in vaes.items()},
              "objects": [store_key(item.path, data) for item in items]}
    out.mkdir(parents=True, exist_ok=True)
    existing = out / INDEX
    if existing.is_file():
        old = {"albedo_background": "black", **_read_header(out)}  # stores made before the option were black
        if {k: v for k, v in old.items() if k != "bundle"} != {k: v for k, v in header.items() if k != "bundle"}:
            raise InputError(f"{existing}: made with other settings, VAEs or data; choose another -o")
    else:  # every shard writes the same bytes: a race between shards is harmless
        atomic_write_bytes(existing, json.dumps(header, indent=1).encode())
    i, n = shard
    chunks = [c for c in range(-(-len(items) // chunk_size)) if c % n == i]
    done = [c for c in chunks if (out / _chunk_name(c)).is_file()]
    todo = [c for c in chunks if c not in set(done)]
    store_dtype = getattr(torch, dtype)
    for k, c in enumerate(todo):
        members = items[c * chunk_size:(c + 1) * chunk_size]
        arrays = [unrotated_arrays(item.path, resolution, azimuth, albedo_background) for item in members]
        tensors: dict[str, torch.Tensor] = {}
        with torch.no_grad():
            for name, vae in vaes.items():
                pick = 0 if name == "geometry_vae" else 1
                means, stds = [], []
                for rot in rotations:  # (n, C, h, w) per rotation, encoded in fixed batches
                    x = torch.from_numpy(np.stack([rotated(*a, rot // 90)[pick] for a in arrays]))
                    m, s = [], []
                    for b in range(0, len(x), batch_size):
                        p = vae.encode(x[b:b + batch_size].to(device)).latent_dist
                        m.append(p.mean.float().cpu())
                        s.append(p.std.float().cpu())
                    means.append(torch.cat(m))
                    stds.append(torch.cat(s))
                tensors[f"{name}.mean"] = torch.stack(means, 1).to(store_dtype).contiguous()
                tensors[f"{name}.std"] = torch.stack(stds, 1).to(store_dtype).contiguous()
            metadata = {}
            if text is not None:
                captions = list(dict.fromkeys(["", *(cap for item in members for cap in item.captions)]))
                # One caption at a time, as the in-memory cache encodes: the values do not depend on batching.
                tensors["contexts"] = torch.stack([text.encode([cap])[0].float().cpu() for cap in captions]
                                                  ).to(store_dtype).contiguous()
                metadata["captions"] = json.dumps(captions)
        atomic_write_bytes(out / _chunk_name(c), save(tensors, metadata=metadata))
        if progress is not None:
            progress(k + 1, len(todo))
    return PrecomputeSummary(out=out, written=len(todo), skipped=len(done),
                             others=-(-len(items) // chunk_size) - len(chunks), objects=len(items))


def _read_header(folder: Path) -> dict:
    path = Path(folder) / INDEX
    try:
        header = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: missing (not a `gimdiff precompute` folder)") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: unreadable ({e})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise InputError(f"{path}: not a gimdiff latents index")
    if header.get("version") != VERSION:
        raise InputError(f"{path}: version {header.get('version')}, this gimdiff reads {VERSION}")
    return header


# -- reading ---------------------------------------------------------------------------------------


class LatentStore:
    """A store opened for training: `sample(index, rotation, caption)` gives one sample's posteriors
    (and context) as numpy arrays. Chunk files open lazily, once per process (DataLoader workers
    each open their own)."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.header = _read_header(self.folder)
        self.resolution = int(self.header["resolution"])
        self.rotations = tuple(self.header["rotations"])
        self.chunk_size = int(self.header["chunk_size"])
        self.has_contexts = bool(self.header["contexts"])
        self._row_of: dict[int, int] = {}  # the run's object index -> the store's object index
        self._files: dict[int, object] = {}
        self._captions: dict[int, dict[str, int]] = {}
        self._pid = os.getpid()
        self.vaes = VAES  # what `sample` reads (set by `check`)

    @property
    def provides(self) -> frozenset[str]:
        """What a stage reading this store needs no encoder for: the VAEs' names, and "contexts"."""
        return frozenset(self.vaes) | ({"contexts"} if self.has_contexts else frozenset())

    def check(self, models, items, data_folder: str | os.PathLike, rotations: tuple[int, ...], where: str,
              kind: str = "pair", albedo_background: str = "black") -> None:
        """Bind the store to a run's objects for a `kind` stage ("base" reads the albedo posteriors
        only, "pair" both); InputError unless it fits (module docstring)."""
        self.vaes = ("albedo_vae",) if kind == "base" else VAES
        name = self.folder / INDEX
        keys = {key: k for k, key in enumerate(self.header["objects"])}
        missing = [store_key(item.path, data_folder) for item in items
                   if store_key(item.path, data_folder) not in keys]
        if missing:
            raise InputError(f"{name}: {len(missing)} of the run's objects are not in the store "
                             f"(first: {missing[0]}); precompute it from this data folder")
        absent = [r for r in rotations if r not in self.rotations]
        if absent:
            raise InputError(f"{name}: {where} draws rotations {list(rotations)}, the store holds {list(self.rotations)}")
        for vae in self.vaes:
            if module_fingerprint(models.module(vae)) != self.header["fingerprints"].get(vae):
                raise InputError(f"{name}: made by another {vae} than this run's (precompute it from the "
                                 f"bundle the run starts from, after any VAE stage)")
        if self.header.get("azimuth", "cossin") != models.azimuth:
            raise InputError(f"{name}: positions in the {self.header.get('azimuth')!r} encoding, the run uses "
                             f"{models.azimuth!r}")
        stored = self.header.get("albedo_background", "black")  # stores made before the option were black
        if stored != albedo_background:
            raise InputError(f"{name}: albedo encoded with a {stored} background, the run's "
                             f"data.albedo_background is {albedo_background}")
        chunks = sorted({keys[store_key(item.path, data_folder)] // self.chunk_size for item in items})
        lost = [c for c in chunks if not (self.folder / _chunk_name(c)).is_file()]
        if lost:
            raise InputError(f"{self.folder / _chunk_name(lost[0])}: missing ({len(lost)} of {len(chunks)} chunks; "
                             f"run every shard of `gimdiff precompute`)")
        self._row_of = {k: keys[store_key(item.path, data_folder)] for k, item in enumerate(items)}
        if self.has_contexts:
            import torch

            stored = torch.from_numpy(self._context(chunks[0], ""))
            fresh = models.text.encode([""])[0].float().cpu()
            if stored.shape != fresh.shape or float((stored - fresh).abs().max()) > CONTEXT_TOLERANCE:
                raise InputError(f"{name}: its contexts come from another text encoder than this run's")

    def _file(self, c: int):
        from safetensors import safe_open

        if os.getpid() != self._pid:  # a forked DataLoader worker: open its own handles
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(c)
        if f is None:
            path = self.folder / _chunk_name(c)
            try:
                f = safe_open(str(path), framework="np")
            except (OSError, ValueError, RuntimeError) as e:  # safetensors raises SafetensorError(Exception)
                raise InputError(f"{path}: unreadable ({e})") from None
            self._files[c] = f
            meta = f.metadata() or {}
            self._captions[c] = {cap: k for k, cap in enumerate(json.loads(meta.get("captions", "[]")))}
        return f

    def _context(self, c: int, caption: str) -> np.ndarray:
        f = self._file(c)
        k = self._captions[c].get(caption)
        if k is None:
            raise InputError(f"{self.folder / _chunk_name(c)}: no context for caption {caption[:60]!r} "
                             f"(the captions changed since the precompute)")
        return np.asarray(f.get_slice("contexts")[k], np.float32)

    def sample(self, index: int, rotation: int, caption: str) -> dict:
        """The run's object `index` in `rotation` quarter turns -> {"posterior": {vae: (mean, std)}
        each (C, h, w) float32, and "context": (L, D) float32 when the store holds contexts}."""
        row = self._row_of[index]
        c, j = divmod(row, self.chunk_size)
        r = self.rotations.index(rotation * 90)
        f = self._file(c)
        out = {"posterior": {name: tuple(np.asarray(f.get_slice(f"{name}.{part}")[j, r], np.float32)
                                         for part in ("mean", "std")) for name in self.vaes}}
        if self.has_contexts:
            out["context"] = self._context(c, caption)
        return out
