"""`gimdiff generate`: text -> textured 3D mesh with one part per chart."""

from __future__ import annotations

import time
from pathlib import Path

import click

from exporters import MESH_SUFFIXES
from gimdiff_cli.cli._output import mesh_options, mesh_settings, message, output_suffix, written


def numbered(path: Path, k: int, n: int) -> Path:
    """OUT.glb for one sample; OUT_000.glb, OUT_001.glb, ... for several."""
    return path if n == 1 else path.with_name(f"{path.stem}_{k:03d}{path.suffix}")


@click.command()
@click.argument("prompt")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              callback=output_suffix(MESH_SUFFIXES), help="OUT.glb or OUT.obj.")
@click.option("--model", envvar="GIMDIFF_MODEL", type=click.Path(exists=True, file_okay=False),
              help="A gimdiff bundle folder (default: $GIMDIFF_MODEL, else the embedded default model).")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--steps", type=click.IntRange(1, 1000), help="Sampling steps (bundle default).")
@click.option("--guidance", type=float, help="Classifier-free guidance scale (bundle default).")
@click.option("--geometry-guidance", type=float, help="Guidance scale of the geometry stream (default: --guidance).")
@click.option("--guidance-rescale", type=click.FloatRange(0, 1), help="Guidance rescale phi (default 0.7).")
@click.option("--negative", default="", help="Negative prompt.")
@click.option("--num-samples", default=1, show_default=True, type=click.IntRange(1, 64),
              help="Samples in one batch, written as OUT_000.glb, OUT_001.glb, ...")
@click.option("--resolution", type=click.IntRange(8, 4096), help="GIM size in pixels (bundle default).")
@click.option("--sampler", type=click.Choice(["dpmpp_2m", "ddim"]), help="Sampler (bundle default).")
@click.option("--min-chart-pixels", type=click.IntRange(0, None),
              help="Drop generated charts smaller than this many pixels, stray specks (default: the model's, else 0: keep all).")
@click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda", "mps"]))
@click.option("--dtype", default="auto", show_default=True, help="auto, float32, float16 or bfloat16.")
@click.option("--backend", default="auto", show_default=True, type=click.Choice(["auto", "torch", "onnx"]))
@click.option("--save-gim", type=click.Path(dir_okay=False), callback=output_suffix((".npz",)),
              help="Also write the decoded GIM (always, even when no surface survives).")
@mesh_options(smooth_default=None)
@click.option("--ip-adapter", type=click.Path(exists=True, dir_okay=False),
              help="A local diffusers-format IP-Adapter .safetensors for the base (image_encoder/ beside it).")
@click.option("--style-image", type=click.Path(exists=True, dir_okay=False), help="The style image for --ip-adapter.")
@click.option("--ip-scale", default=1.0, show_default=True, type=float, help="IP-Adapter strength.")
def generate(prompt, output, model, seed, steps, guidance, geometry_guidance, guidance_rescale, negative,
             num_samples, resolution, sampler, min_chart_pixels, device, dtype, backend, save_gim, ip_adapter, style_image, ip_scale,
             **options) -> None:
    """Generate a textured 3D object from PROMPT."""
    from exporters import atomic_write_bytes, export_mesh
    from exporters.png import png_bytes
    from gimdiff_cli.errors import InputError
    from gimdiff_cli.generate import GenerateRequest, generate as run
    from gimdiff_cli.gim import save_gim as write_gim
    from gimdiff_cli.mesh import extract_mesh
    from gimdiff_cli.preview import gim_figure
    from gimdiff_cli.runtime import open_backend

    if model is None:  # the small model shipped in the package (docs/default-model.md)
        from gimdiff_cli.models.default import default_model

        model = default_model(backend)
    if bool(ip_adapter) != bool(style_image):
        raise click.UsageError("--ip-adapter and --style-image go together")
    start = time.perf_counter()
    engine = open_backend(model, backend=backend, device=device, dtype=dtype)
    message(f"model {model} on {getattr(engine, 'device', backend)} ({time.perf_counter() - start:.1f} s)")
    style = engine.attach_style(Path(ip_adapter), Path(style_image), ip_scale) if ip_adapter else None
    req = GenerateRequest(prompt=prompt, negative=negative, num_samples=num_samples, seed=seed, steps=steps,
                          guidance=guidance, geometry_guidance=geometry_guidance, guidance_rescale=guidance_rescale,
                          resolution=resolution, sampler=sampler, style=style,
                          min_chart_pixels=min_chart_pixels)
    with click.progressbar(length=steps or engine.settings.get("defaults", {}).get("steps", 25),
                           label="gimdiff: sampling", file=click.get_text_stream("stderr")) as bar:
        result = run(engine, req, progress=lambda i, n: bar.update(1))
    settings, preview, explode = mesh_settings(options)
    if settings["smooth"] is None:  # the bundle's choice: a model that makes stair-stepped charts says so
        settings["smooth"] = int(engine.settings.get("defaults", {}).get("smooth", 0))
    paths, empty = [], []
    for k, gim in enumerate(result.gims):
        if save_gim:
            paths.append(write_gim(gim, numbered(Path(save_gim), k, num_samples)))
        mesh = extract_mesh(gim, **settings)
        if preview:
            figure = gim_figure(gim, explode=explode, mesh=mesh)
            paths.append(atomic_write_bytes(numbered(Path(preview), k, num_samples), png_bytes(figure)))
        if not mesh.parts:
            empty.append(k)
            continue
        paths += export_mesh(mesh, numbered(Path(output), k, num_samples))
    t = result.timings
    message(f"text {t['text']:.2f} s, sampling {t['sampling']:.2f} s, decode {t['decode']:.2f} s, "
            f"total {time.perf_counter() - start:.1f} s")
    written(paths)
    if empty:
        raise InputError(f"{output}: no surface survived in sample(s) {', '.join(map(str, empty))} "
                         "(the decoded mask is empty: is the model trained?)")
