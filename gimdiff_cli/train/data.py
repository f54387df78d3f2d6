"""Training data: GIMs from a `convert` folder, chart-aware resampling, and a stateless sample order.

| array (one sample)  | shape          | dtype   | content                                                        |
|---------------------|----------------|---------|----------------------------------------------------------------|
| `geometry`          | (C + 1, r, r)  | float32 | model-space positions (`to_model_space`, C = 4 for cossin), then the mask as +-1 |
| `albedo`            | (3, r, r)      | float32 | sRGB albedo mapped from 0..255 to [-1, 1]; outside the mask black or bled (`unrotated_arrays`) |
| `caption`           | str            |         | one of the object's captions, or "" (no captions, or dropped)   |
| `seed`              | int            |         | seeds this sample's noise (VAE posterior draws, diffusion noise) |
| `timestep`          | int            |         | its diffusion timestep, uniform in [0, T)                       |

**The order is a pure function of (seed, stage, position).** Epoch e of stage s visits the objects
in the permutation `default_rng([seed, s, e]).permutation(n)`; the epochs are concatenated into
one global stream, optimiser step k takes the positions [k B, (k + 1) B) (B the global batch),
and rank r of W takes the r-th contiguous slice of W, split into grad_accum micro-batches. Every
random choice of a sample (rotation, caption, dropout, timestep, noise seed) is drawn from
`default_rng([seed, s, position])`. So each sample is seen once per epoch across all ranks, no rank
repeats another's samples, a resumed run needs no data state at all, and the samples of a step are
the same whatever the number of processes or accumulation steps.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.gim import load_gim, to_model_space
from gimdiff_cli.train.config import ALBEDO_BACKGROUNDS


@dataclass(frozen=True)
class Item:
    """One training object: its GIM file and its captions (possibly none)."""

    path: Path
    captions: tuple[str, ...]


def read_items(folder: str | Path) -> list[Item]:
    """The objects a `gimdiff convert DIR -o OUTDIR` folder holds (the last `ok` row per source)."""
    from gimdiff_cli.convert.batch import MANIFEST, read_manifest, row_gim

    folder = Path(folder)
    if not (folder / MANIFEST).is_file():
        raise InputError(f"{folder / MANIFEST}: missing (data.path must be a `gimdiff convert DIR -o OUTDIR` folder)")
    items = []
    for source, row in sorted(read_manifest(folder).items()):
        if row.get("status") != "ok":
            continue
        path = row_gim(folder, source, row)
        if not path.is_file():
            raise InputError(f"{folder / MANIFEST}: {source} is 'ok' but {path} is missing")
        caps = row.get("captions") or []
        if not isinstance(caps, list) or not all(isinstance(c, str) for c in caps):
            raise InputError(f"{folder / MANIFEST}: {source} has captions {json.dumps(caps)[:80]}, want a list of strings")
        items.append(Item(path, tuple(caps)))
    if not items:
        raise InputError(f"{folder / MANIFEST}: no object converted successfully (no 'ok' row)")
    return items


# -- resampling and augmentation (numpy, pure) -------------------------------------------------


def resample_gim(xyz: np.ndarray, mask: np.ndarray, chart: np.ndarray, albedo: np.ndarray,
                 size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) xyz, (H, W) mask, (H, W) chart, (H, W, 3) albedo -> the same at size x size.

    Positions are never averaged across charts. An integer downscale pools each f x f block
    chart-aware: the block's most frequent chart wins, the output pixel is valid when that chart
    covers at least half the block, and its position and albedo are the means over that chart's
    pixels only. Any other ratio (and every upscale) takes the nearest pixel, the pixel centres
    mapped exactly. Returns float32 xyz (0 outside), bool mask, uint8 albedo.
    """
    h, w = mask.shape
    if (h, w) == (size, size):
        return xyz, mask, albedo
    if h == w and h % size == 0:
        return _pool(xyz, mask, chart, albedo, h // size)
    rows = ((np.arange(size) + 0.5) * h / size).astype(np.int64)
    cols = ((np.arange(size) + 0.5) * w / size).astype(np.int64)
    m = mask[np.ix_(rows, cols)]
    p = xyz[np.ix_(rows, cols)].astype(np.float32)
    p[~m] = 0.0
    return p, m, albedo[np.ix_(rows, cols)]


def _pool(xyz, mask, chart, albedo, f: int):
    s = mask.shape[0] // f

    def blocks(a):  # (H, W, ...) -> (s, s, f*f, ...)
        return a.reshape(s, f, s, f, *a.shape[2:]).swapaxes(1, 2).reshape(s, s, f * f, *a.shape[2:])

    ids = np.where(mask, chart, -1).astype(np.int64)
    b = blocks(ids)
    count = ((b[..., :, None] == b[..., None, :]).sum(-1)) * (b >= 0)  # (s, s, f*f): votes for each pixel's chart
    best = np.take_along_axis(b, count.argmax(-1)[..., None], -1)[..., 0]
    win = (b == best[..., None]) & (best[..., None] >= 0)  # (s, s, f*f): the winning chart's pixels
    n = win.sum(-1)
    valid = n * 2 >= f * f
    wt = win[..., None].astype(np.float64)
    xyz_out = (blocks(xyz.astype(np.float64)) * wt).sum(2) / np.maximum(n, 1)[..., None]
    xyz_out[~valid] = 0.0
    alb = blocks(albedo.astype(np.float64))
    alb_out = np.where(valid[..., None], (alb * wt).sum(2) / np.maximum(n, 1)[..., None], alb.mean(2))
    return xyz_out.astype(np.float32), valid, np.round(alb_out).astype(np.uint8)


def sample_arrays(path: Path, resolution: int, rotation: int, azimuth: str,
                  albedo_background: str = "black") -> tuple[np.ndarray, np.ndarray]:
    """One GIM file -> (geometry (C + 1, r, r), albedo (3, r, r)) float32, rotated by `rotation`
    quarter turns on the image axes (the same for both: they stay pixel-aligned)."""
    return rotated(*unrotated_arrays(path, resolution, azimuth, albedo_background), rotation)


def unrotated_arrays(path: Path, resolution: int, azimuth: str,
                     albedo_background: str = "black") -> tuple[np.ndarray, np.ndarray]:
    """`sample_arrays` before the rotation: (geometry (C + 1, r, r), albedo (3, r, r)) float32.

    albedo_background: "black" keeps the atlas as stored (converted atlases are black outside the
    charts); "bleed" sets every pixel outside the mask to the colour of its nearest chart pixel, at
    the training resolution (`bled`). Exported textures are bled anyway, so the
    background is never seen; bled, it has no edges for an albedo VAE to spend its latents on
    (benchmarks/albedo_background.py)."""
    if albedo_background not in ALBEDO_BACKGROUNDS:
        raise ValueError(f"albedo_background: want one of {', '.join(ALBEDO_BACKGROUNDS)}, got {albedo_background!r}")
    gim = load_gim(path)
    xyz, mask, albedo = resample_gim(gim.xyz, gim.mask, gim.chart, gim.albedo, resolution)
    pos = to_model_space(xyz, mask, azimuth)
    geometry = np.concatenate([pos, np.where(mask, 1.0, -1.0).astype(np.float32)[..., None]], -1)
    geometry = np.ascontiguousarray(geometry.transpose(2, 0, 1), dtype=np.float32)
    albedo = np.ascontiguousarray(albedo.transpose(2, 0, 1), dtype=np.float32) / 127.5 - 1.0
    return geometry, bled(geometry, albedo) if albedo_background == "bleed" else albedo


def bled(geometry: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """(C + 1, r, r) geometry (the mask last, +-1) and (3, r, r) albedo -> the albedo with every pixel
    outside the mask set to a nearest chart pixel's value (mesh.texture.nearest_inside, as
    bleed_texture does for exported textures); without chart pixels, a copy."""
    from gimdiff_cli.mesh.texture import nearest_inside

    inside = geometry[-1] > 0
    if inside.all() or not inside.any():
        return albedo.copy()
    rows, cols = nearest_inside(inside)
    return np.ascontiguousarray(albedo[:, rows, cols])


def rotated(geometry: np.ndarray, albedo: np.ndarray, rotation: int) -> tuple[np.ndarray, np.ndarray]:
    """Both (C, r, r) arrays turned by `rotation` quarter turns (counter-clockwise, as np.rot90)."""
    k = int(rotation) % 4
    return (np.ascontiguousarray(np.rot90(geometry, k, axes=(1, 2))),
            np.ascontiguousarray(np.rot90(albedo, k, axes=(1, 2))))


# -- the stateless order --------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleSpec:
    """What one position of the stream draws: which object and how it is augmented."""

    index: int
    rotation: int  # quarter turns
    caption: str
    seed: int
    timestep: int


@dataclass(frozen=True)
class SampleStream:
    """The global sample stream of one stage (module docstring)."""

    items: tuple[Item, ...]
    seed: int
    stage: int
    rotations: tuple[int, ...] = (0, 90, 180, 270)
    caption_dropout: float = 0.1
    num_train_timesteps: int = 1000

    def order(self, epoch: int) -> np.ndarray:
        return _order(self.seed, self.stage, epoch, len(self.items))

    def spec(self, position: int) -> SampleSpec:
        n = len(self.items)
        index = int(self.order(position // n)[position % n])
        rng = np.random.default_rng([self.seed, self.stage, position, 1])
        rotation = int(self.rotations[rng.integers(len(self.rotations))]) // 90
        caps = self.items[index].captions
        pick = int(rng.integers(max(len(caps), 1)))
        drop = rng.random() < self.caption_dropout
        timestep = int(rng.integers(self.num_train_timesteps))
        seed = int(rng.integers(2**62))
        caption = "" if drop or not caps else caps[pick]
        return SampleSpec(index, rotation, caption, seed, timestep)

    def micro_batch(self, step: int, micro: int, rank: int, world: int, grad_accum: int, batch_size: int) -> list[SampleSpec]:
        """The samples of micro-batch `micro` of optimiser step `step` on `rank`."""
        per_rank = batch_size // world
        size = per_rank // grad_accum
        start = step * batch_size + rank * per_rank + micro * size
        return [self.spec(q) for q in range(start, start + size)]


@lru_cache(maxsize=4)
def _order(seed: int, stage: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([seed, stage, epoch]).permutation(n)


def micro_batch_size(batch_size: int, world: int, grad_accum: int, where: str = "stage") -> int:
    """batch_size / (world x grad_accum), or InputError when it does not divide."""
    if batch_size % (world * grad_accum):
        raise InputError(f"{where}: batch_size {batch_size} does not divide into {world} process(es) x "
                         f"grad_accum {grad_accum}")
    return batch_size // (world * grad_accum)


class GIMDataset:
    """Map-style dataset keyed by SampleSpec (a torch DataLoader's batch_sampler yields lists of them).

    Decoded, resampled arrays are kept in memory up to `cache_bytes` (per process: each DataLoader
    worker holds its own): reading and resampling a GIM is a pure function of its file, so a
    cached sample is exactly a fresh one. Once the budget is full, new objects are read each time."""

    def __init__(self, stream: SampleStream, resolution: int, azimuth: str, cache_bytes: int = 0, latents=None,
                 albedo_background: str = "black", bleed_target: bool = False):
        self.stream, self.resolution, self.azimuth = stream, int(resolution), azimuth
        self.albedo_background = albedo_background  # unrotated_arrays
        self.bleed_target = bleed_target  # also "albedo_target": the albedo bled (an albedo_vae stage's target)
        self.cache_bytes, self._cache, self._used = int(cache_bytes), {}, 0
        self.latents = latents  # a checked latents.LatentStore: posteriors instead of images

    def __getitem__(self, spec: SampleSpec) -> dict:
        keys = {"caption": spec.caption, "seed": spec.seed, "timestep": spec.timestep, "index": spec.index,
                "rotation": spec.rotation, "resolution": self.resolution}
        if self.latents is not None:
            return {**self.latents.sample(spec.index, spec.rotation, spec.caption), **keys}
        arrays = self._cache.get(spec.index)
        if arrays is None:
            arrays = unrotated_arrays(self.stream.items[spec.index].path, self.resolution, self.azimuth,
                                      self.albedo_background)
            if self.bleed_target:  # (a bled albedo is its own bled target)
                arrays = (*arrays, bled(*arrays) if self.albedo_background == "black" else arrays[1])
            size = sum(a.nbytes for a in arrays)
            if self._used + size <= self.cache_bytes:
                self._cache[spec.index], self._used = arrays, self._used + size
        geometry, albedo = rotated(*arrays[:2], spec.rotation)
        if self.bleed_target:
            keys["albedo_target"] = np.ascontiguousarray(np.rot90(arrays[2], spec.rotation, axes=(1, 2)))
        return {"geometry": geometry, "albedo": albedo, **keys}


def collate(samples: list[dict]) -> dict:
    """Stack samples into a batch: tensors for arrays and numbers, lists for captions, seeds and keys.
    Samples from a latent store carry "posterior" ({vae: (mean, std)}) and maybe "context" instead
    of "geometry" and "albedo"."""
    import torch

    def stack(arrays) -> torch.Tensor:
        return torch.from_numpy(np.stack(list(arrays)))

    batch = {name: stack(s[name] for s in samples) for name in ("geometry", "albedo", "albedo_target", "context")
             if name in samples[0]}
    if "posterior" in samples[0]:
        batch["posterior"] = {vae: tuple(stack(s["posterior"][vae][k] for s in samples) for k in (0, 1))
                              for vae in samples[0]["posterior"]}
    return {**batch, **{key: [s[key] for s in samples] for key in ("caption", "seed", "index", "rotation")},
            "resolution": samples[0]["resolution"],
            "timestep": torch.tensor([s["timestep"] for s in samples], dtype=torch.long)}


def micro_batches(stream: SampleStream, resolution: int, azimuth: str, *, start_step: int, steps: int, rank: int,
                  world: int, grad_accum: int, batch_size: int, num_workers: int = 0, cache_bytes: int = 0,
                  latents=None, pin_memory: bool = False, albedo_background: str = "black",
                  bleed_target: bool = False):
    """Collated micro-batches for optimiser steps [start_step, steps), grad_accum per step, in order.
    cache_bytes: memory for decoded arrays, per process (GIMDataset); latents: a checked LatentStore
    to read instead of the GIMs; pin_memory: page-locked batches, for non-blocking copies to a GPU;
    albedo_background: unrotated_arrays; bleed_target: also the bled albedo (GIMDataset)."""
    from torch.utils.data import DataLoader

    keys = ([stream.micro_batch(k, j, rank, world, grad_accum, batch_size) for j in range(grad_accum)]
            for k in range(start_step, steps))
    sampler = _Flatten(keys, (steps - start_step) * grad_accum)
    return DataLoader(GIMDataset(stream, resolution, azimuth, cache_bytes, latents, albedo_background, bleed_target),
                      batch_sampler=sampler,
                      collate_fn=collate, num_workers=num_workers, pin_memory=pin_memory,
                      persistent_workers=False, prefetch_factor=4 if num_workers else None)


class _Flatten:
    """A batch sampler over a lazily built list of lists of specs (DataLoader wants len and iter)."""

    def __init__(self, groups, length: int):
        self.groups, self.length = groups, length

    def __len__(self) -> int:
        return self.length

    def __iter__(self):
        for group in self.groups:
            yield from group
