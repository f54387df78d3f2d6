"""Slot layouts: every object of a group (a category) in one fixed atlas layout.

`convert` packs each object's charts by size, so two chairs rarely share a layout: within a
category any two atlases overlap by a mask IoU of 0.4-0.6 (docs/default-model.md, "Layouts"), and
a small diffusion model trained on them samples blends of the layouts. A slot template fixes the
layout for a group of objects: K rectangles in the R x R image, each holding one chart, the
charts of every object matched to the slots by where they are in 3D and how large they are.

    template = fit_template([chart_info(g) for g in gims], resolution=64, gap=4)
    slotted = apply_template(gim, template)        # a GIM at 64 px whose chart k sits in slot k
    slot_folder(SRC, OUT, group_of, resolution=64) # a `convert` batch folder -> its slotted copy

Matching. A chart is described by its 3D centroid and the extent of its 3D bounding box (unit-box
units, 6 numbers); an object's charts go to distinct slots by the assignment of least total
squared distance (Hungarian). `fit_template` starts from the object with the most charts and
alternates assignment and slot means (k-means with one chart per slot per object), so K is the
largest chart count of the group. The median chart count's worth of most used slots are the
core; any other slot costs `core_penalty` more, so that objects with the usual number of charts
all fill the core slots and only extra charts go elsewhere (without it, a mushroom whose cap is
flatter than most took the slots fitted to other mushrooms' spots).

Orientation. Each slot carries the mean 3D directions of its charts' image axes (the average
step in xyz per pixel along +x and +y); a chart is turned by the quarter turn (never a mirror:
triangle winding, hence outward normals, is kept) that best aligns its axes with the slot's,
so that a table top's front edge lands on the same side of its slot in every object.

Resampling. The turned chart is stretched onto its slot rectangle: every output pixel averages
S x S sub-samples, each a bilinear read of the chart's own pixels (weights renormalised over
them, so positions are never mixed across charts or with the background); the pixel is inside
the chart when at least half of its sub-samples' nearest source pixels are. Convert the
sources at a higher resolution than the slots (4x: 256 px for 64 px slots) so that the slots
downsample.

Slot sizes. A slot's size is a high quantile of its charts' 3D sizes (per image axis); the
slots are packed as boxes by convert's packer (pack.py) at the largest common scale, `gap`
empty pixels apart, and every side under `min_across` pixels at that scale is grown to it (and
the slots packed again), so that thin parts (legs, poles, hoops) get a latent cell across
instead of a pixel.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from gimdiff_cli.convert.pack import pack_charts
from gimdiff_cli.errors import InputError
from gimdiff_cli.gim.image import GeometryImage, load_gim, save_gim

SUBSAMPLES = 4  # S: sub-samples per output pixel along each axis
TEMPLATES = "slots.json"  # a slotted folder's templates, by group
FIT_ITERATIONS = 6
# Slot sizes: the 90 % quantile of the charts' 3D sizes, so that few charts are shrunk into their
# slot (shrinking coarsens them; stretching a smaller chart costs nothing), and at least a latent
# cell (4 px) across, so that a chair leg or a lamp pole is a surface, not a seam (measured on 20
# synth objects a category, docs/default-model.md).
SIZE_QUANTILE = 0.9
MIN_ACROSS = 4.0
# Added to the squared descriptor distance (unit-box units^2: a few tenths between parts) of a
# non-core slot; 0 gives the first version of this module (session 9's first slot run).
CORE_PENALTY = 1.0


@dataclass(frozen=True, eq=False)
class ChartInfo:
    """The charts of one GIM, as the template sees them (n charts).

    ids: (n,) int32 chart ids in the GIM; desc: (n, 6) float64 3D centroid and bounding-box extent
    (unit-box units); axes: (n, 2, 3) float64 unit 3D directions of the image's +x and +y steps
    (zero where the chart has no step along that axis); size: (n, 2) float64 3D length along +x
    and +y (pixel count of the chart's box times the mean step length).
    """

    ids: np.ndarray
    desc: np.ndarray
    axes: np.ndarray
    size: np.ndarray


@dataclass(frozen=True, eq=False)
class SlotTemplate:
    """K slots of a resolution x resolution image.

    desc: (K, 6) float64 the slots' mean chart descriptors (ChartInfo.desc); axes: (K, 2, 3)
    float64 the directions a chart's +x and +y should run along once placed; rects: (K, 4) int64
    (x0, y0, x1, y1) half-open pixel rectangles; penalty: (K,) float64 added to the cost of
    putting a chart in the slot (0 for the core slots, `core_penalty` for the others).
    """

    resolution: int
    desc: np.ndarray
    axes: np.ndarray
    rects: np.ndarray
    penalty: np.ndarray

    def __post_init__(self) -> None:
        if self.penalty.shape != (len(self.rects),):
            raise ValueError(f"penalty has shape {self.penalty.shape}, want ({len(self.rects)},)")

    @property
    def num_slots(self) -> int:
        return len(self.rects)

    def to_json(self) -> dict:
        return {"resolution": self.resolution, "desc": self.desc.round(6).tolist(),
                "axes": self.axes.round(6).tolist(), "rects": self.rects.tolist(),
                "penalty": self.penalty.round(6).tolist()}

    @classmethod
    def from_json(cls, d: dict, source: str = "slot template") -> SlotTemplate:
        try:
            rects = np.asarray(d["rects"], np.int64).reshape(-1, 4)
            t = cls(int(d["resolution"]), np.asarray(d["desc"], np.float64).reshape(-1, 6),
                    np.asarray(d["axes"], np.float64).reshape(-1, 2, 3), rects,
                    np.asarray(d.get("penalty", np.zeros(len(rects))), np.float64).reshape(-1))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{source}: not a slot template ({e})") from None
        if not (len(t.desc) == len(t.axes) == len(t.rects) >= 1):
            raise InputError(f"{source}: {len(t.desc)} descriptors, {len(t.axes)} axes, {len(t.rects)} rectangles")
        r = t.rects
        if (r[:, :2] < 0).any() or (r[:, 2:] > t.resolution).any() or (r[:, 2:] <= r[:, :2]).any():
            raise InputError(f"{source}: a slot rectangle lies outside the {t.resolution} px image or is empty")
        return t


def chart_info(gim: GeometryImage) -> ChartInfo:
    """The descriptors, axes and sizes of every chart of `gim` (ChartInfo)."""
    ids = gim.chart_ids.astype(np.int32)
    chart = np.where(gim.mask, gim.chart, -1)
    xyz = gim.xyz.astype(np.float64)
    n = len(ids)
    desc, axes, size = np.zeros((n, 6)), np.zeros((n, 2, 3)), np.zeros((n, 2))
    # Steps between 4-neighbours of one chart: +x (along a row) and +y (down a column).
    steps = []
    for axis in (1, 0):
        a = [slice(None), slice(None)]
        b = [slice(None), slice(None)]
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        same = (chart[tuple(a)] == chart[tuple(b)]) & (chart[tuple(a)] >= 0)
        steps.append((chart[tuple(a)][same], (xyz[tuple(b)] - xyz[tuple(a)])[same]))
    for i, c in enumerate(ids):
        ys, xs = np.nonzero(chart == c)
        p = xyz[ys, xs]
        lo, hi = p.min(0), p.max(0)
        desc[i] = np.concatenate([p.mean(0), hi - lo])
        extent = (xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        for j, (owner, d) in enumerate(steps):
            d = d[owner == c]
            if len(d):
                mean = d.mean(0)
                norm = np.linalg.norm(mean)
                axes[i, j] = mean / norm if norm > 1e-12 else 0.0
                size[i, j] = extent[j] * np.linalg.norm(d, axis=1).mean()
    return ChartInfo(ids, desc, axes, size)


# The quarter turns as np.rot90(image, k): the turned image's (+x, +y) steps, as signed picks of
# the original's (+x, +y) (derivation: rot90 maps new[i, j] = old[j, W - 1 - i]).
_TURNS = np.array([[[1, 0], [0, 1]], [[0, 1], [-1, 0]], [[-1, 0], [0, -1]], [[0, -1], [1, 0]]], np.float64)


def turned_axes(axes: np.ndarray) -> np.ndarray:
    """(..., 2, 3) image-axis directions -> (4, ..., 2, 3): the same after np.rot90 by k = 0..3."""
    return np.einsum("kab,...bc->k...ac", _TURNS, axes)


def best_turns(axes: np.ndarray, slot_axes: np.ndarray) -> np.ndarray:
    """(n, 2, 3) chart axes and (n, 2, 3) slot axes -> (n,) int k of the best-aligned np.rot90."""
    score = (turned_axes(axes) * slot_axes[None]).sum((-1, -2))  # (4, n)
    return score.argmax(0)


def assign(desc: np.ndarray, slot_desc: np.ndarray, penalty: np.ndarray | None = None) -> np.ndarray:
    """(n, 6) chart and (K, 6) slot descriptors, n <= K, optional (K,) slot penalties -> (n,)
    distinct slots of least total cost (squared distance + penalty)."""
    cost = ((desc[:, None, :] - slot_desc[None, :, :]) ** 2).sum(-1)
    if penalty is not None:
        cost = cost + penalty[None, :]
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(desc), np.int64)
    out[rows] = cols
    return out


def fit_template(infos: list[ChartInfo], resolution: int, gap: int = 4, min_across: float = MIN_ACROSS,
                 size_quantile: float = SIZE_QUANTILE, core_penalty: float = CORE_PENALTY,
                 iterations: int = FIT_ITERATIONS) -> SlotTemplate:
    """One layout for every object of `infos` (module docstring). Raises InputError for an empty group."""
    infos = [i for i in infos if len(i.ids)]
    if not infos:
        raise InputError("a slot template needs at least one object with a chart")
    seed = max(range(len(infos)), key=lambda k: len(infos[k].ids))
    slot_desc, slot_axes = infos[seed].desc.copy(), infos[seed].axes.copy()
    k = len(slot_desc)
    core = int(np.median([len(i.ids) for i in infos]))
    penalty = np.zeros(k)
    for _ in range(iterations):
        members: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = [[] for _ in range(k)]
        for info in infos:
            slots = assign(info.desc, slot_desc, penalty)
            turns = best_turns(info.axes, slot_axes[slots])
            axes = turned_axes(info.axes)[turns, np.arange(len(slots))]
            size = np.where((turns % 2 == 1)[:, None], info.size[:, ::-1], info.size)
            for i, s in enumerate(slots):
                members[s].append((info.desc[i], axes[i], size[i]))
        for s, m in enumerate(members):
            if m:
                slot_desc[s] = np.mean([d for d, _, _ in m], axis=0)
                mean_axes = np.mean([a for _, a, _ in m], axis=0)
                norm = np.linalg.norm(mean_axes, axis=-1, keepdims=True)
                slot_axes[s] = np.where(norm > 1e-12, mean_axes / np.maximum(norm, 1e-12), slot_axes[s])
        # The `core` most used slots are free, the rest cost core_penalty: an object with the usual
        # number of charts then fills the same slots as every other, and only extra charts (a
        # mushroom's spots, a fourth crown) go elsewhere.
        penalty = np.full(k, float(core_penalty))
        penalty[np.argsort(-np.array([len(m) for m in members]), kind="stable")[:core]] = 0.0
    used = [s for s in range(k) if members[s]]
    sizes = np.maximum(np.array([np.quantile([z for _, _, z in members[s]], size_quantile, axis=0) for s in used]),
                       1e-6)
    packing = pack_charts(sizes, resolution, gap=gap, margin=0, min_pixels=0.0)
    # Grow sides under min_across pixels at the packed scale, then pack again (each growth lowers the
    # scale a little, so a few rounds settle it).
    for _ in range(FIT_ITERATIONS):
        grown = np.maximum(sizes, min_across / packing.scale)
        if np.allclose(grown, sizes):
            break
        sizes = grown
        packing = pack_charts(sizes, resolution, gap=gap, margin=0, min_pixels=0.0)
    axes = slot_axes[used]
    # A slot the packer turned holds its charts turned once more (np.rot90 k = 1).
    axes = np.where(packing.turned[:, None, None], turned_axes(axes)[1], axes)
    return SlotTemplate(int(resolution), slot_desc[used], axes, packing.boxes.astype(np.int64), penalty[used])


def apply_template(gim: GeometryImage, template: SlotTemplate, subsamples: int = SUBSAMPLES) -> GeometryImage:
    """`gim` with each chart turned and stretched onto its slot (module docstring): a GIM at the
    template's resolution whose chart ids are slot indices. A GIM with more charts than the
    template has slots keeps its largest ones (by pixel count) and records the rest in
    meta.layout (`dropped`, `dropped_share` of its pixels)."""
    info = chart_info(gim)
    r = template.resolution
    xyz = np.zeros((r, r, 3), np.float32)
    albedo = np.zeros((r, r, 3), np.uint8)
    chart = np.full((r, r), -1, np.int32)
    layout = {"kind": "slots", "slots": template.num_slots}
    keep = np.arange(len(info.ids))
    if len(info.ids) > template.num_slots:  # more charts than any object the template was fitted on
        ids, pixels = np.unique(gim.chart[gim.mask], return_counts=True)
        keep = np.sort(np.argsort(-pixels, kind="stable")[:template.num_slots])
        layout.update(dropped=int(len(ids) - len(keep)), dropped_share=round(1 - pixels[keep].sum() / pixels.sum(), 6))
    if len(keep):
        slots = assign(info.desc[keep], template.desc, template.penalty)
        turns = best_turns(info.axes[keep], template.axes[slots])
        for c, s, k in zip(info.ids[keep], slots, turns):
            x0, y0, x1, y1 = template.rects[s]
            p, a, inside = _stretch(gim, int(c), int(k), y1 - y0, x1 - x0, subsamples)
            xyz[y0:y1, x0:x1][inside] = p[inside]
            albedo[y0:y1, x0:x1][inside] = a[inside]
            chart[y0:y1, x0:x1][inside] = s
    mask = chart >= 0
    meta = {**gim.meta, "resolution": [r, r], "layout": layout}
    return GeometryImage(xyz=xyz, mask=mask, albedo=albedo, chart=chart, meta=meta)


def _stretch(gim: GeometryImage, c: int, turn: int, h: int, w: int, s: int):
    """Chart c of `gim`, turned by np.rot90 k = turn, resampled onto h x w pixels:
    (positions (h, w, 3) float32, albedo (h, w, 3) uint8, inside (h, w) bool)."""
    ys, xs = np.nonzero((gim.chart == c) & gim.mask)
    box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    own = np.rot90((gim.chart[box] == c) & gim.mask[box], turn)
    pos = np.rot90(gim.xyz[box].astype(np.float64), turn)
    alb = np.rot90(gim.albedo[box].astype(np.float64), turn)
    ch, cw = own.shape
    # Sub-sample centres in the source box's pixel coordinates (pixel centres at integers).
    fy = ((np.arange(h * s) + 0.5) / (h * s)) * ch - 0.5
    fx = ((np.arange(w * s) + 0.5) / (w * s)) * cw - 0.5
    gy, gx = np.meshgrid(fy, fx, indexing="ij")
    hit = own[np.clip(np.rint(gy), 0, ch - 1).astype(np.int64), np.clip(np.rint(gx), 0, cw - 1).astype(np.int64)]
    y0 = np.clip(np.floor(gy), 0, ch - 1).astype(np.int64)
    x0 = np.clip(np.floor(gx), 0, cw - 1).astype(np.int64)
    y1, x1 = np.minimum(y0 + 1, ch - 1), np.minimum(x0 + 1, cw - 1)
    ty, tx = np.clip(gy - y0, 0, 1), np.clip(gx - x0, 0, 1)
    wsum = np.zeros(gy.shape)
    psum, asum = np.zeros((*gy.shape, 3)), np.zeros((*gy.shape, 3))
    for yy, xx, wt in ((y0, x0, (1 - ty) * (1 - tx)), (y0, x1, (1 - ty) * tx), (y1, x0, ty * (1 - tx)), (y1, x1, ty * tx)):
        wt = wt * own[yy, xx]
        wsum += wt
        psum += wt[..., None] * pos[yy, xx]
        asum += wt[..., None] * alb[yy, xx]
    ok = hit & (wsum > 1e-9)
    p = np.where(ok[..., None], psum / np.maximum(wsum, 1e-12)[..., None], 0.0)
    a = np.where(ok[..., None], asum / np.maximum(wsum, 1e-12)[..., None], 0.0)

    def blocks(v):  # (h s, w s, ...) -> sums over each output pixel's s x s sub-samples
        return v.reshape(h, s, w, s, *v.shape[2:]).sum((1, 3))

    n = blocks(ok.astype(np.float64))
    inside = n * 2 >= s * s
    pos_out = (blocks(p) / np.maximum(n, 1)[..., None]).astype(np.float32)
    alb_out = np.clip(blocks(a) / np.maximum(n, 1)[..., None] + 0.5, 0, 255).astype(np.uint8)
    return pos_out, alb_out, inside


def save_templates(templates: dict[str, SlotTemplate], path: str | os.PathLike) -> Path:
    """Write {group: template} as JSON (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({g: t.to_json() for g, t in sorted(templates.items())}, indent=1))
    os.replace(tmp, path)
    return path


def load_templates(path: str | os.PathLike) -> dict[str, SlotTemplate]:
    """The inverse of `save_templates`; InputError naming the file when it is not one."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read slot templates ({e})") from None
    if not isinstance(raw, dict) or not raw:
        raise InputError(f"{path}: want a JSON object of group -> slot template")
    return {g: SlotTemplate.from_json(t, f"{path}: {g}") for g, t in raw.items()}


def slot_folder(src: str | os.PathLike, out: str | os.PathLike, group_of: Callable[[str], str], resolution: int,
                gap: int = 4, min_across: float = MIN_ACROSS, core_penalty: float = CORE_PENALTY, templates: dict[str, SlotTemplate] | None = None,
                progress: Callable[[int, int], None] | None = None) -> dict[str, SlotTemplate]:
    """A `convert` batch folder (manifest.jsonl, GIMs at a higher resolution) -> `out`: every
    converted GIM in its group's slot layout at `resolution`, the manifest rows copied (captions
    kept, `output` rewritten) and the templates in OUT/slots.json. group_of: a manifest row's
    `source` -> its group (a category). Templates are fitted on each group's GIMs unless given
    (a held-out set laid out as the training set was). Returns the templates."""
    from gimdiff_cli.convert.batch import MANIFEST, read_manifest, row_gim

    src, out = Path(src), Path(out)
    rows = [r for _, r in sorted(read_manifest(src).items()) if r.get("status") == "ok"]
    if not rows:
        raise InputError(f"{src}: no converted GIMs in its {MANIFEST}")
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(group_of(r["source"]), []).append(r)
    fitted = dict(templates or {})
    out.mkdir(parents=True, exist_ok=True)
    lines, done = [], 0
    for g, members in sorted(groups.items()):
        gims = [load_gim(row_gim(src, r["source"], r)) for r in members]
        if g not in fitted:
            if templates is not None:
                raise InputError(f"{src}: group {g!r} has no slot template (templates for {', '.join(sorted(fitted))})")
            fitted[g] = fit_template([chart_info(x) for x in gims], resolution, gap=gap, min_across=min_across,
                                     core_penalty=core_penalty)
        for r, gim in zip(members, gims):
            rel = Path(r["source"]).with_suffix(".npz")
            slotted = apply_template(gim, fitted[g])
            save_gim(slotted, out / rel)
            dropped = {k: slotted.meta["layout"][k] for k in ("dropped", "dropped_share") if k in slotted.meta["layout"]}
            lines.append(json.dumps({**r, "output": str(out / rel), "layout": "slots", "group": g, **dropped}))
            done += 1
            if progress:
                progress(done, len(rows))
    save_templates({g: fitted[g] for g in groups}, out / TEMPLATES)
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, out / MANIFEST)
    return fitted

