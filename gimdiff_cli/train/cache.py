"""Exact in-memory caches of what a stage's frozen encoders make of the training data.

In `base` and `pair` stages the text encoder and both VAE encoders are frozen, and a small data
set is revisited dozens of times: on the 2-core CPU the default model trains on, encoding the
captions and the two images took a third of every pair step (docs/benchmarks.md, "Training").
These caches keep, per stage:

| cache     | key                        | value                                  | when                        |
|-----------|----------------------------|----------------------------------------|-----------------------------|
| contexts  | caption                    | text context (L, D) float32            | base, pair                  |
| posteriors| (VAE, object, rotation)    | posterior mean and std (C, h, w) float32 | albedo: base, pair; geometry: pair |

**Exact, whatever the history.** A miss is encoded on its own (batch of one), so a cached value is
the value a fresh computation gives, bit for bit: a resumed run, or one on more processes, gets
the same numbers as an uninterrupted one whichever entries happened to be cached. (Batched
encoding would tie a value to the batch it was first seen in, through padding and kernel
choice, at the 1e-7 level.)

**All or nothing, decided up front.** `plan` sizes both caches before the stage starts
(every caption, every object in every rotation) and turns one on only when it fits the memory
budget (`data.cache_mb`) and the stage visits each entry at least twice on average. A cache that
cannot hold its whole set would be a partial, history-dependent one; and a large data set seen
once or twice (a GPU run at 768 px) gains nothing from caching and would pay for one-at-a-time
encoding. Decoded training arrays are cached separately by `data.GIMDataset` in what is left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

__all__ = ["FrozenEncodings", "plan"]

MIN_VISITS = 2  # a cache must expect at least this many reads per entry to pay for batch-1 misses


@dataclass(eq=False)
class FrozenEncodings:
    """Text contexts and VAE posteriors of one stage, cached when `plan` said so."""

    text: object                       # models.text: .encode(list[str]) -> (B, L, D)
    vaes: dict[str, nn.Module]         # name -> frozen VAE
    cache_contexts: bool = False
    cache_posteriors: tuple[str, ...] = ()
    _contexts: dict = field(default_factory=dict)
    _posteriors: dict = field(default_factory=dict)

    @torch.no_grad()
    def context(self, captions: list[str]) -> torch.Tensor:
        """captions (B,) -> (B, L, D) text contexts."""
        if not self.cache_contexts:
            return self.text.encode(list(captions))
        for c in dict.fromkeys(captions):
            if c not in self._contexts:
                self._contexts[c] = self.text.encode([c])[0]
        return torch.stack([self._contexts[c] for c in captions])

    @torch.no_grad()
    def posterior(self, name: str, x: torch.Tensor, keys: list[tuple[int, int]] | None) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B, C_in, H, W) images, keys: (object index, rotation) each -> posterior mean and std,
        (B, C, h, w) float32 each. keys may be None when this VAE is not cached."""
        vae = self.vaes[name]
        if name not in self.cache_posteriors:
            p = vae.encode(x).latent_dist
            return p.mean.float(), p.std.float()
        if keys is None:
            raise ValueError(f"{name} posteriors are cached: the batch needs its (index, rotation) keys")
        for k, key in enumerate(keys):
            if (name, key) not in self._posteriors:
                p = vae.encode(x[k:k + 1]).latent_dist
                self._posteriors[name, key] = (p.mean.float()[0], p.std.float()[0])
        mean, std = zip(*(self._posteriors[name, key] for key in keys))
        return torch.stack(mean), torch.stack(std)

    def describe(self) -> str:
        """What is cached, in words: "contexts, albedo_vae posteriors"."""
        return ", ".join((["contexts"] if self.cache_contexts else []) + [f"{n} posteriors" for n in self.cache_posteriors])

    @property
    def nbytes(self) -> int:
        tensors = [*self._contexts.values(), *(t for pair in self._posteriors.values() for t in pair)]
        return sum(t.numel() * t.element_size() for t in tensors)


def plan(kind: str, text, vaes: dict[str, nn.Module], captions: set[str], objects: int, rotations: int,
         resolution: int, samples: int, budget_bytes: int,
         precomputed: frozenset[str] = frozenset()) -> tuple[FrozenEncodings, int]:
    """The stage's caches and the bytes they will take when full (module docstring).

    kind: "base" (albedo latents, contexts) or "pair" (both latents, contexts); any other kind
    gets no caches. captions: every caption of the data set ("" is added: caption dropout).
    samples: the samples this process draws in the stage (steps x its share of the batch).
    precomputed: what a latent store provides ("contexts", VAE names): never cached.
    """
    from gimdiff_cli.models.geometry_vae import latent_shape

    used = {"base": ("albedo_vae",), "pair": ("albedo_vae", "geometry_vae")}.get(kind)
    if used is None or budget_bytes <= 0:
        return FrozenEncodings(text, vaes), 0
    contexts = len(captions | {""})
    wanted = [("contexts", contexts, contexts * text.encode([""])[0].numel() * 4)]  # (what, entries, bytes when full)
    for name in used:
        entries = objects * rotations
        wanted.append((name, entries, entries * 2 * math.prod(latent_shape(vaes[name], resolution)) * 4))
    on, total = [], 0
    wanted = [w for w in wanted if w[0] not in precomputed]
    for what, entries, size in sorted(wanted, key=lambda w: w[2]):  # the smallest first: most entries per byte
        if samples >= MIN_VISITS * entries and total + size <= budget_bytes:
            on.append(what)
            total += size
    return FrozenEncodings(text, vaes, cache_contexts="contexts" in on,
                           cache_posteriors=tuple(n for n in used if n in on)), total
