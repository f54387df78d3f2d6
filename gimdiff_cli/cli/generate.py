"""`gimdiff generate`: text -> textured 3D mesh with one part per chart; or a file of prompts ->
one mesh per prompt under a folder, with a manifest (gimdiff_cli/generate_batch.py)."""

from __future__ import annotations

import sys
import time
from functools import partial
from pathlib import Path

import click

from exporters import MESH_SUFFIXES
from gimdiff_cli.cli._output import BESIDE, mesh_options, mesh_settings, message, output_suffix, written

BATCH_SIZE = 8  # prompts per sampler batch with --prompts (docs/benchmarks.md measures it)


def numbered(path: Path, k: int, n: int) -> Path:
    """OUT.glb for one sample; OUT_000.glb, OUT_001.glb, ... for several."""
    return path if n == 1 else path.with_name(f"{path.stem}_{k:03d}{path.suffix}")


@click.command()
@click.argument("prompt", required=False)
@click.option("--prompts", "prompts_file", type=click.Path(exists=True, dir_okay=False),
              help="A file of prompts instead of PROMPT: one a line (blank lines and # comments skipped), or "
                   "JSONL (.jsonl) with prompt and optional seed, negative, name; -o is then a folder.")
@click.option("-o", "--output", required=True, type=click.Path(),
              help="OUT.glb or OUT.obj; with --prompts a folder (OUTDIR/NAME.glb ..., OUTDIR/manifest.jsonl).")
@click.option("--model", envvar="GIMDIFF_MODEL", type=click.Path(exists=True, file_okay=False),
              help="A gimdiff bundle folder (default: $GIMDIFF_MODEL, else the embedded default model).")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed (with --prompts: of every prompt that names none; a repeated prompt takes the next).")
@click.option("--steps", type=click.IntRange(1, 1000), help="Sampling steps (bundle default).")
@click.option("--guidance", type=float, help="Classifier-free guidance scale (bundle default).")
@click.option("--geometry-guidance", type=float, help="Guidance scale of the geometry stream (default: --guidance).")
@click.option("--guidance-rescale", type=click.FloatRange(0, 1), help="Guidance rescale phi (default 0.7).")
@click.option("--guidance-interval", metavar="LOW,HIGH", callback=lambda ctx, param, value: _interval(value),
              help="Guide only at noise levels sigma/alpha in (LOW, HIGH], HIGH inf for no bound; 0,inf guides "
                   "every step (default: the model's, else every step).")
@click.option("--negative", default="", help="Negative prompt (with --prompts: of every prompt that names none).")
@click.option("--num-samples", default=1, show_default=True, type=click.IntRange(1, 64),
              help="Samples in one batch, written as OUT_000.glb, OUT_001.glb, ...")
@click.option("--format", "fmt", type=click.Choice(["glb", "obj"]), help="Mesh format with --prompts [default: glb].")
@click.option("--batch-size", type=click.IntRange(1, 256),
              help=f"Prompts sampled together with --prompts [default: {BATCH_SIZE}].")
@click.option("--resolution", type=click.IntRange(8, 4096), help="GIM size in pixels (bundle default).")
@click.option("--sampler", type=click.Choice(["dpmpp_2m", "ddim"]), help="Sampler (bundle default).")
@click.option("--min-chart-pixels", type=click.IntRange(0, None),
              help="Drop generated charts smaller than this many pixels, stray specks (default: the model's, else 0: keep all).")
@click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda", "mps"]))
@click.option("--dtype", default="auto", show_default=True, help="auto, float32, float16 or bfloat16.")
@click.option("--backend", default="auto", show_default=True, type=click.Choice(["auto", "torch", "onnx"]))
@click.option("--save-gim", type=click.Path(dir_okay=False), is_flag=False, flag_value=BESIDE, metavar="[NPZ]",
              callback=output_suffix((".npz",), beside=True),
              help="Also write the decoded GIM (always, even when no surface survives); without NPZ: next to each "
                   "mesh.")
@mesh_options(smooth_default=None, preview_beside=True)
@click.option("--ip-adapter", type=click.Path(exists=True, dir_okay=False),
              help="A local diffusers-format IP-Adapter .safetensors for the base (image_encoder/ beside it).")
@click.option("--style-image", type=click.Path(exists=True, dir_okay=False), help="The style image for --ip-adapter.")
@click.option("--ip-scale", default=1.0, show_default=True, type=float, help="IP-Adapter strength.")
def generate(prompt, prompts_file, output, model, seed, negative, num_samples, fmt, batch_size, device, dtype,
             backend, save_gim, ip_adapter, style_image, ip_scale, **options) -> None:
    """Generate a textured 3D object from PROMPT, or one per prompt of --prompts FILE."""
    mesh, preview, explode = _mesh_choice(options)
    sampling = options  # what mesh_settings left: steps, guidance, resolution, sampler, ...
    if (prompt is None) == (prompts_file is None):
        raise click.UsageError("give a PROMPT or --prompts FILE" + (", not both" if prompt is not None else ""))
    if bool(ip_adapter) != bool(style_image):
        raise click.UsageError("--ip-adapter and --style-image go together")
    open_engine = partial(_open, model, backend, device, dtype, ip_adapter, style_image, ip_scale)
    if prompts_file is None:
        if fmt or batch_size:
            raise click.UsageError(f"--{'format' if fmt else 'batch-size'} goes with --prompts "
                                   "(the suffix of -o picks the format of one object)")
        output_suffix(MESH_SUFFIXES)(click.get_current_context(), _param("output"), output)
        _generate_one(open_engine, prompt, Path(output), seed, negative, num_samples, mesh, preview, explode,
                      save_gim, sampling)
        return
    if num_samples != 1:
        raise click.UsageError("--num-samples takes one PROMPT: with --prompts, repeat a line instead "
                               "(each repeat takes the next seed)")
    for name, value in (("--save-gim", save_gim), ("--preview", preview)):
        if value not in (None, BESIDE):
            raise click.UsageError(f"{name} takes no path with --prompts: each file goes next to its mesh")
    _generate_file(open_engine, prompts_file, Path(output), seed, negative, fmt or "glb", batch_size or BATCH_SIZE,
                   save_gim is not None, preview is not None, mesh, explode, sampling)


def _interval(value: str | None):
    """--guidance-interval LOW,HIGH -> (low, high or None), or None when not given."""
    from gimdiff_cli.errors import InputError
    from gimdiff_cli.generate import parse_guidance_interval

    if value is None:
        return None
    try:
        return parse_guidance_interval(value)
    except InputError as e:
        raise click.BadParameter(str(e)) from None


def _bar(length: int, label: str):
    """A progress bar on stderr (stdout carries only the written paths)."""
    return click.progressbar(length=length, label=f"gimdiff: {label}", file=sys.stderr)


def _param(name: str) -> click.Parameter:
    return next(p for p in click.get_current_context().command.params if p.name == name)


def _mesh_choice(options: dict):
    """Pop the mesh options -> (api.MeshOptions, preview path or BESIDE or None, explode)."""
    from gimdiff_cli.api import MeshOptions

    settings, preview, explode = mesh_settings(options)
    return MeshOptions(**settings), preview, explode


def _open(model, backend, device, dtype, ip_adapter, style_image, ip_scale):
    """Open the model (None: the embedded default) -> (api.Model, IP-Adapter style or None)."""
    from gimdiff_cli.api import open_model

    start = time.perf_counter()
    engine = open_model(model, backend=backend, device=device, dtype=dtype)
    message(f"model {engine.path} on {engine.device} ({time.perf_counter() - start:.1f} s)")
    style = engine.attach_style(ip_adapter, style_image, ip_scale) if ip_adapter else None
    return engine, style


def _warn_unfamiliar(engine, prompts: list[str]) -> None:
    """One line for each distinct prompt the model's card says it does not know, and for an empty
    one (an unset shell variable, most likely); both still run."""
    for text in dict.fromkeys(prompts):
        if not text.strip():
            message("warning: the prompt is empty: an unconditional sample, of any category the model knows")
            continue
        line = engine.check_prompt(text)
        if line is not None:
            message(line)


def _generate_one(open_engine, prompt: str, output: Path, seed: int, negative: str, num_samples: int, mesh,
                  preview, explode: float, save_gim, sampling: dict) -> None:
    """One prompt, num_samples objects: OUT.glb, or OUT_000.glb, OUT_001.glb, ..."""
    from gimdiff_cli.api import NoSurface, Prompt
    from gimdiff_cli.errors import InputError
    from gimdiff_cli.generate_batch import companion

    start = time.perf_counter()
    engine, style = open_engine()
    _warn_unfamiliar(engine, [prompt])
    with _bar(sampling["steps"] or engine.default_steps, "sampling") as bar:
        samples = engine.generate_batch([Prompt(prompt, seed, negative)], num_samples=num_samples, style=style,
                                        progress=lambda i, n: bar.update(1), **sampling)
    paths, empty = [], []
    for k, sample in enumerate(samples):
        out = numbered(output, k, num_samples)
        if save_gim is not None:
            paths.append(sample.save_gim(companion(out, ".npz") if save_gim == BESIDE else
                                         numbered(Path(save_gim), k, num_samples)))
        if preview is not None:
            paths.append(sample.preview(companion(out, ".png") if preview == BESIDE else
                                        numbered(Path(preview), k, num_samples), explode=explode, options=mesh))
        try:
            paths += sample.save(out, mesh)
        except NoSurface:
            empty.append(k)
    t = samples[0].timings
    message(f"text {t['text']:.2f} s, sampling {t['sampling']:.2f} s, decode {t['decode']:.2f} s, "
            f"total {time.perf_counter() - start:.1f} s")
    written(paths)
    if empty:
        raise InputError(f"{output}: no surface survived in sample(s) {', '.join(map(str, empty))} "
                         "(the decoded mask is empty: is the model trained?)")


def _generate_file(open_engine, prompts_file: str, outdir: Path, seed: int, negative: str, fmt: str, batch_size: int,
                   save_gim: bool, preview: bool, mesh, explode: float, sampling: dict) -> None:
    """Every prompt of the file, batch_size to a sampler batch, into OUTDIR with its manifest."""
    from gimdiff_cli.generate_batch import MANIFEST, BatchSummary, plan_batch, read_prompts, run_batch

    start = time.perf_counter()
    jobs = read_prompts(prompts_file, seed=seed, negative=negative)  # a bad line stops us before the model loads
    plan = plan_batch(jobs, outdir, fmt=fmt, save_gim=save_gim, preview=preview)
    message(f"{prompts_file}: {len(jobs)} prompts, {plan.already_done} already done")
    if plan.todo:
        engine, style = open_engine()
        _warn_unfamiliar(engine, [job.prompt.text for job in plan.todo])
        with _bar(len(plan.todo), "generating") as bar:
            summary = run_batch(engine, plan, batch_size=batch_size, mesh=mesh, explode=explode, style=style,
                                progress=lambda row: bar.update(1), **sampling)
    else:  # all done: not even the model is opened
        summary = BatchSummary(already_done=plan.already_done)
    for row in summary.rows:
        if row["status"] != "ok":
            message(f"{row['name']}: failed: {row['error']}")
    message(f"{summary.ok} generated, {summary.failed} failed, {summary.already_done} already done -> "
            f"{outdir / MANIFEST} ({time.perf_counter() - start:.1f} s)")
    written([*summary.written, outdir / MANIFEST])
    if summary.exit_code:
        raise SystemExit(summary.exit_code)
