"""The Python API, the same one the commands run on: open a model once, generate many times, get
GIMs and meshes back as objects and write them; convert and extract as functions (docs/api.md).

    import gimdiff_cli

    model = gimdiff_cli.open_model()                 # the embedded default model
    mug = model.generate("a red mug", seed=1)        # a Sample: .gim, .mesh(), .save(), ...
    mug.save("mug.glb")
    chair, lamp = model.generate_batch(["a wooden chair", "a desk lamp"])   # one sampler batch

| name                  | does                                                                  |
|-----------------------|-----------------------------------------------------------------------|
| `open_model(path)`    | a bundle (None: the embedded default model) -> `Model`                |
| `Model.generate`      | one prompt -> `Sample`                                                |
| `Model.generate_batch`| several prompts (`str` or `Prompt`) sampled together -> `[Sample]`    |
| `Sample`              | `.gim`, `.mesh(...)`, `.save(path)`, `.save_gim(path)`, `.preview(path)` |
| `MeshOptions`         | how a GIM becomes a mesh: the commands' mesh options and defaults     |
| `extract(gim)`        | GIM (or .npz path) -> `MeshParts`                                     |
| `export(mesh, path)`  | `MeshParts` -> .glb or .obj (+ .mtl, .png), atomically                |
| `convert_mesh(path)`  | mesh file -> `ConvertResult` (`.gim`, `.report`)                      |
| `save_preview(gim, path)` | the figure row (albedo atlas, textured, clay) as a PNG            |

`convert_mesh` is not called `convert`: that name is the `gimdiff_cli.convert` package, which
would shadow the function as soon as anything imported it.

Nothing heavy is imported here: onnxruntime or torch load when a model is opened, trimesh and
scipy when a mesh is converted or extracted. Library code never prints; `progress` callbacks
report instead.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

from gimdiff_cli.errors import InputError
from gimdiff_cli.generate import GenerateRequest, Prompt, generate
from gimdiff_cli.gim import GeometryImage, load_gim, save_gim

if TYPE_CHECKING:  # (for the annotations only: these import trimesh and scipy)
    from gimdiff_cli.convert.pipeline import ConvertResult
    from gimdiff_cli.mesh import MeshParts

Progress = Callable[[int, int], None]
DEFAULT_SMOOTH_RADIUS = 2  # mesh.smooth.DEFAULT_RADIUS (not imported: it would load scipy; a test keeps them equal)


class NoSurface(InputError):
    """A mesh with no faces was to be written: no 2x2 block of valid pixels within one chart."""


@dataclass(frozen=True)
class MeshOptions:
    """How a GIM becomes a mesh: the mesh options of `gimdiff extract` and `gimdiff generate`,
    with the same defaults (docs/mesh.md; a test keeps the two in step)."""

    merge_parts: bool = False           # one mesh instead of one part per chart
    stitch: bool = True                 # zipper the seams between charts closed
    crease_angle: float | None = 60.0   # degrees: sharper edges keep hard normals; None or >= 180: all smooth
    max_faces: int | None = None        # polygon budget (quadric decimation, parts in proportion)
    smooth: int | None = None           # within-chart smoothing iterations before triangulating; None: the
                                        # model's default for a generated GIM (bundle defaults.smooth), else 0
    smooth_radius: int | None = None    # its window half-size in pixels; None: the model's default for a
                                        # generated GIM (bundle defaults.smooth_radius), else 2
    max_edge_ratio: float = 16.0        # the jump guard K (mesh.triangulate.DEFAULT_MAX_EDGE_RATIO); 0 = off
    diagonal: str = "crease"            # how 2x2 blocks split (mesh.triangulate.DIAGONALS; DEFAULT_DIAGONAL)

    def extract_kwargs(self, default_smooth: int = 0, default_smooth_radius: int = DEFAULT_SMOOTH_RADIUS) -> dict:
        """-> keyword arguments of `gimdiff_cli.mesh.extract_mesh`; `default_smooth` and
        `default_smooth_radius` stand in for smooth and smooth_radius None."""
        crease = None if self.crease_angle is None or self.crease_angle >= 180 else float(self.crease_angle)
        return {"merge_parts": self.merge_parts, "stitch": self.stitch, "crease_angle": crease,
                "max_faces": self.max_faces, "max_edge_ratio": self.max_edge_ratio, "diagonal": self.diagonal,
                "smooth": default_smooth if self.smooth is None else self.smooth,
                "smooth_radius": default_smooth_radius if self.smooth_radius is None else self.smooth_radius}


def model_smoothing(defaults: dict) -> dict:
    """A bundle's generation `defaults` -> how its generated GIMs are smoothed, as extract_mesh
    keywords: {"smooth": iterations (0 when unset), "smooth_radius": window half-size in pixels}."""
    return {"smooth": int(defaults.get("smooth", 0)),
            "smooth_radius": int(defaults.get("smooth_radius", DEFAULT_SMOOTH_RADIUS))}


def mesh_options(options: MeshOptions | None = None, **overrides) -> MeshOptions:
    """`options` (default: MeshOptions()) with the fields named in `overrides` replaced."""
    return replace(options or MeshOptions(), **overrides)


def extract(gim: GeometryImage | str | os.PathLike, options: MeshOptions | None = None, *,
            default_smooth: int = 0, default_smooth_radius: int = DEFAULT_SMOOTH_RADIUS, **overrides) -> MeshParts:
    """A GIM (or the path of a GIM .npz) -> its mesh: one part per chart, UVs at pixel centres, the
    albedo as texture, with `options` and `overrides` (MeshOptions' fields). A GIM with no 2x2
    block of valid pixels within a chart gives a mesh without parts, which `export` refuses."""
    from gimdiff_cli.mesh import extract_mesh

    gim = gim if isinstance(gim, GeometryImage) else load_gim(gim)
    kwargs = mesh_options(options, **overrides).extract_kwargs(default_smooth, default_smooth_radius)
    return extract_mesh(gim, **kwargs)


def export(mesh: MeshParts, path: str | os.PathLike) -> list[Path]:
    """Write `mesh` to `path` by its suffix: .glb, or .obj with its .mtl and .png beside it, each
    through a temporary file and a rename -> the paths written, the main file last. Raises
    NoSurface for a mesh without parts and InputError for another suffix."""
    from exporters import MESH_SUFFIXES, export_mesh

    if Path(path).suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: want a file ending in {' or '.join(MESH_SUFFIXES)}")
    if not mesh.parts:
        raise NoSurface(f"{path}: no surface to write (no 2x2 block of valid pixels within one chart)")
    return export_mesh(mesh, path)


def save_preview(gim: GeometryImage, path: str | os.PathLike, mesh: MeshParts | None = None,
                 explode: float = 0.0) -> Path:
    """Write the GIM's figure row (albedo atlas | textured render | clay render, and an exploded
    view when `explode` > 0) as a PNG, atomically. `mesh`: what to render (default: the GIM's
    plain extraction); the atlas alone when it has no surface."""
    from exporters import atomic_write_bytes
    from exporters.png import png_bytes
    from gimdiff_cli.preview import gim_figure

    return atomic_write_bytes(path, png_bytes(gim_figure(gim, explode=explode, mesh=mesh)))


def convert_mesh(path: str | os.PathLike, resolution: int = 768, *, min_manual_uv: float = 0.0,
                 chart_gap: int | None = None, measure: bool = False,
                 notify: Callable[[str], None] | None = None) -> ConvertResult:
    """A mesh file (GLB, glTF, OBJ, PLY, ...) -> `ConvertResult`: `.gim`, a resolution x
    resolution GeometryImage whose charts are the mesh's UV islands, and `.report` (charts,
    hand-UV fraction, coverage, warnings, ...; docs/convert.md). chart_gap: empty pixels between
    charts (None: 2). measure: add the conversion quality to the report (chamfer_pct, area_ratio,
    p99_pct: point-to-surface distances against the source, in % of its bounding-box diagonal).
    notify: called with one line before a step that may take minutes (xatlas on a large mesh
    without UVs). Raises InputError for a file that cannot be converted (Rejected below
    `min_manual_uv`)."""
    from gimdiff_cli.convert.pipeline import GAP_PIXELS, convert_mesh as convert

    result = convert(path, resolution=resolution, min_manual_uv=min_manual_uv,
                     gap=GAP_PIXELS if chart_gap is None else chart_gap, notify=notify)
    if measure:
        from gimdiff_cli.convert.quality import conversion_quality

        result.report.update(conversion_quality(path, result.gim))
    return result


@dataclass(eq=False)
class Sample:
    """One generated object: its GIM, and how to mesh, write and picture it.

    gim: the decoded GeometryImage; its meta holds prompt, negative, seed, sample, steps, guidance.
    prompt: the Prompt it came from; index: which of that prompt's samples it is (0 .. n - 1).
    default_smooth, default_smooth_radius: the model's smoothing defaults (iterations, window
        half-size in pixels), used where MeshOptions.smooth and smooth_radius are None.
    timings: seconds of the sampler batch it was part of (text, sampling, decode), shared by
        every sample of that batch.
    """

    gim: GeometryImage
    prompt: Prompt
    index: int = 0
    default_smooth: int = 0
    default_smooth_radius: int = DEFAULT_SMOOTH_RADIUS
    timings: dict = field(default_factory=dict)
    _mesh: tuple = field(default=(), init=False, repr=False)  # (MeshOptions, MeshParts) of the last mesh()

    def mesh(self, options: MeshOptions | None = None, **overrides) -> MeshParts:
        """The mesh for `options` and `overrides` (MeshOptions' fields; defaults as the commands').
        The last one is kept, so save() and preview() with the same options extract once."""
        opts = mesh_options(options, **overrides)
        if not self._mesh or self._mesh[0] != opts:
            self._mesh = (opts, extract(self.gim, opts, default_smooth=self.default_smooth,
                                        default_smooth_radius=self.default_smooth_radius))
        return self._mesh[1]

    def save(self, path: str | os.PathLike, options: MeshOptions | None = None, **overrides) -> list[Path]:
        """Write the mesh to `path` (.glb or .obj, see `export`) -> the paths written, main file
        last. Raises NoSurface when no surface survived extraction."""
        return export(self.mesh(options, **overrides), path)

    def save_gim(self, path: str | os.PathLike) -> Path:
        """Write the GIM as .npz (docs/format.md), atomically; also when it has no surface."""
        return save_gim(self.gim, path)

    def preview(self, path: str | os.PathLike, explode: float = 0.0, options: MeshOptions | None = None,
                **overrides) -> Path:
        """Write the figure row of the GIM and its mesh as a PNG (see `save_preview`)."""
        return save_preview(self.gim, path, mesh=self.mesh(options, **overrides), explode=explode)


class Model:
    """A model bundle opened once for many generations (`open_model`).

    path: the bundle folder; backend: the runtime backend (runtime/__init__.py documents it)."""

    def __init__(self, backend, path: str | os.PathLike) -> None:
        self.backend = backend
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"Model({str(self.path)!r}, device={self.device!r})"

    @property
    def device(self) -> str:
        """Where it runs, in words ("onnxruntime CPUExecutionProvider", "cuda", ...)."""
        return str(getattr(self.backend, "device", "unknown"))

    @property
    def defaults(self) -> dict:
        """The bundle's generation defaults: steps, guidance, resolution, sampler, smooth, ..."""
        return self.backend.settings.get("defaults", {})

    @property
    def default_steps(self) -> int:
        return int(self.defaults.get("steps", 25))

    def check_prompt(self, prompt: str) -> str | None:
        """One warning line when `prompt` is far from everything the model was trained on (its
        model card's prompt check, gimdiff_cli/model_card.py), else None. Generation still runs."""
        from gimdiff_cli.model_card import prompt_warning, read_card, sentences_from_context

        if not hasattr(self, "_card"):
            self._card = read_card(self.path)  # once per model; None when the bundle has no card
        return prompt_warning(self._card, sentences_from_context(self.backend.encode_text), prompt)

    def attach_style(self, ip_adapter: str | os.PathLike, style_image: str | os.PathLike, scale: float = 1.0):
        """Attach an IP-Adapter (torch bundles) -> the style to pass as `style=`."""
        return self.backend.attach_style(Path(ip_adapter), Path(style_image), scale)

    def generate(self, prompt: str, *, seed: int = 0, negative: str = "", **settings) -> Sample:
        """One object from `prompt`; settings as `generate_batch` (None: the bundle's defaults)."""
        if {"num_samples", "batch_size"} & settings.keys():
            raise TypeError("generate() makes one Sample: use generate_batch() for num_samples or batch_size")
        return self.generate_batch([Prompt(prompt, seed, negative)], **settings)[0]

    def generate_batch(self, prompts: Sequence[str | Prompt], *, seed: int = 0, negative: str = "",
                       num_samples: int = 1, batch_size: int | None = None, steps: int | None = None,
                       guidance: float | None = None, geometry_guidance: float | None = None,
                       guidance_rescale: float | None = None,
                       guidance_interval: tuple[float, float | None] | None = None, resolution: int | None = None,
                       sampler: str | None = None, min_chart_pixels: int | None = None, style=None,
                       progress: Progress | None = None) -> list[Sample]:
        """Sample every prompt together, `batch_size` prompts to a sampler batch (None: all at
        once) -> num_samples Samples per prompt, in order (prompt 0's, then prompt 1's, ...).

        prompts: texts, or Prompt(text, seed, negative) for a seed or negative prompt of its own;
            a text takes `seed` and `negative`. A prompt's samples equal those of generating it
            alone with the same seed (gimdiff_cli/generate.py says how exactly).
        steps, guidance (the albedo stream's scale), geometry_guidance, guidance_rescale,
            guidance_interval ((low, high): guide only at noise levels sigma/alpha in (low, high],
            high None for no bound; (0, None) guides every step), resolution (pixels), sampler
            ("dpmpp_2m" or "ddim"), min_chart_pixels: None takes the bundle's default. style: from
            `attach_style`.
        progress(step, total) after each sampler step, total = steps x sampler batches.
        """
        items = [p if isinstance(p, Prompt) else Prompt(str(p), seed, negative) for p in prompts]
        if num_samples < 1 or (batch_size is not None and batch_size < 1):
            raise ValueError(f"num_samples {num_samples} and batch_size {batch_size} must be >= 1")
        size = batch_size or max(len(items), 1)
        chunks = [items[i:i + size] for i in range(0, len(items), size)]
        total = (steps or self.default_steps) * len(chunks)
        smooth = {f"default_{k}": v for k, v in model_smoothing(self.defaults).items()}
        samples: list[Sample] = []
        for c, chunk in enumerate(chunks):
            req = GenerateRequest(batch=tuple(chunk), num_samples=num_samples, steps=steps, guidance=guidance,
                                  geometry_guidance=geometry_guidance, guidance_rescale=guidance_rescale,
                                  guidance_interval=guidance_interval, resolution=resolution, sampler=sampler, style=style,
                                  min_chart_pixels=min_chart_pixels)
            done = c * (total // len(chunks))
            step = (lambda i, n, done=done: progress(done + i, total)) if progress else None
            result = generate(self.backend, req, progress=step)
            samples += [Sample(gim, chunk[k // num_samples], k % num_samples, timings=result.timings, **smooth)
                        for k, gim in enumerate(result.gims)]
        return samples


def open_model(path: str | os.PathLike | None = None, backend: str = "auto", device: str = "auto",
               dtype: str = "auto") -> Model:
    """Open a model bundle -> Model. path None: the embedded default model (its ONNX form, or the
    torch form for backend "torch"). backend: auto (what the bundle was made for), torch or onnx;
    device: auto, cpu, cuda or mps; dtype: auto, float32, float16 or bfloat16 (torch)."""
    from gimdiff_cli.runtime import open_backend

    if path is None:  # the small model shipped in the package (docs/default-model.md)
        from gimdiff_cli.models.default import default_model

        path = default_model(backend)
    return Model(open_backend(path, backend=backend, device=device, dtype=dtype), path)


__all__ = ["GeometryImage", "MeshOptions", "Model", "NoSurface", "Prompt", "Sample", "convert_mesh", "export",
           "extract", "load_gim", "mesh_options", "open_model", "save_gim", "save_preview"]
