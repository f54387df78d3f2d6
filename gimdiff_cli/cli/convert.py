"""`gimdiff convert`: meshes -> multi-chart geometry images (one file, or a folder in parallel)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from gimdiff_cli.cli._output import message, output_suffix, parse_shard, written


@click.command()
@click.argument("mesh", type=click.Path(exists=True))
@click.option("-o", "--output", required=True, type=click.Path(),
              help="OUT.npz for one mesh; a folder when MESH is a folder.")
@click.option("--resolution", default=768, show_default=True, type=click.IntRange(8, 4096), help="GIM size in pixels.")
@click.option("--preview", type=click.Path(dir_okay=False), callback=output_suffix((".png",)),
              help="Also write a PNG: albedo atlas | textured render | clay render (one mesh only).")
@click.option("--explode", default=0.0, type=click.FloatRange(0, 10), help="Add an exploded view to --preview.")
@click.option("--report", is_flag=True,
              help="Measure the conversion: islands merged, surface covered, Chamfer distance and area ratio.")
@click.option("--min-manual-uv", default=0.0, show_default=True, type=click.FloatRange(0, 1),
              help="Skip meshes whose hand-unwrapped area fraction is below this (the paper used 0.8).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 256), help="Parallel processes (folders).")
@click.option("--shard", default=None, callback=parse_shard, metavar="I/N", help="Convert only shard I of N of a folder.")
@click.option("--captions", type=click.Path(exists=True, dir_okay=False),
              help="CSV (id,caption) or JSONL captions to join into the manifest (folders).")
@click.option("--timeout", default=600.0, show_default=True, type=click.FloatRange(0),  # = batch.DEFAULT_TIMEOUT (tested)
              help="Seconds an input of a folder may take before it is stopped and recorded as failed (0: no limit).")
@click.option("--chart-gap", default=2, show_default=True, type=click.IntRange(1, 64),
              help="Empty pixels between charts (training data for a model of latent factor f: f).")
def convert(mesh, output, resolution, preview, explode, report, min_manual_uv, workers, shard, captions,
            timeout, chart_gap) -> None:
    """Convert a textured mesh (GLB, glTF, OBJ, PLY, ...) into a geometry image, charts taken
    from its own UV atlas; or every mesh under a folder, writing OUTDIR/manifest.jsonl."""
    if Path(mesh).is_dir():
        if preview:
            raise click.BadParameter("--preview takes one mesh, not a folder", param_hint="--preview")
        _convert_folder(Path(mesh), Path(output), resolution, workers, shard, captions, report, min_manual_uv, chart_gap,
                        timeout or None)
        return
    if Path(output).suffix.lower() != ".npz":
        raise click.BadParameter(f"{output}: want a file ending in .npz", param_hint="-o")
    _convert_file(mesh, output, resolution, preview, explode, report, min_manual_uv, chart_gap)


def _convert_file(mesh, output, resolution, preview, explode, report, min_manual_uv, gap) -> None:
    from gimdiff_cli.api import convert_mesh, save_gim, save_preview

    start = time.perf_counter()
    result = convert_mesh(mesh, resolution=resolution, min_manual_uv=min_manual_uv, chart_gap=gap, measure=report,
                          notify=message)
    r = result.report
    for w in r["warnings"]:
        message(f"warning: {w}")
    paths = [save_gim(result.gim, output)]
    if preview:
        paths.append(save_preview(result.gim, preview, explode=explode))
    charts = "1 chart" if r["charts"] == 1 else f"{r['charts']} charts"
    message(f"{mesh}: {charts} ({r['charts_mirrored']} mirrored, {r['charts_xatlas']} from xatlas), "
            f"hand UVs {r['hand_uv_fraction']:.0%}, coverage {r['coverage']:.0%}, {time.perf_counter() - start:.2f} s")
    if report:
        message(f"{mesh}: {r['islands_merged']} small islands merged into {r['clusters']} charts, "
                f"{r['charts_dropped']} charts left out, {r['area_covered']:.4%} of the surface covered")
        message(f"{mesh}: Chamfer {r['chamfer_pct']:.4f} % of the diagonal, area ratio {r['area_ratio']:.4f}, "
                f"p99 {r['p99_pct']:.3f} %")
    written(paths)


def _convert_folder(root, outdir, resolution, workers, shard, captions, report, min_manual_uv, gap, timeout) -> None:
    from gimdiff_cli.convert.batch import MANIFEST, MESH_SUFFIXES, run_batch

    def progress(n: int, total: int, row: dict) -> None:
        reason = f": {row['reason']}" if row.get("reason") else ""
        message(f"[{n}/{total}] {row['status']} {row['source']} ({row['seconds']:.1f} s){reason}")

    summary = run_batch(root, outdir, resolution=resolution, workers=workers, shard=shard,
                        captions=Path(captions) if captions else None, report=report,
                        min_manual_uv=min_manual_uv, progress=progress, gap=gap, timeout=timeout)
    if not (summary.rows or summary.already_done):  # a mistyped folder, or an empty shard of a job array
        message(f"warning: no mesh files ({', '.join(MESH_SUFFIXES)}) under {root}")
    message(f"{summary.ok} converted, {summary.skipped} skipped, {summary.errors} failed, "
            f"{summary.already_done} already done -> {outdir / MANIFEST}")
    written([row["output"] for row in summary.rows if row["status"] == "ok"] + [outdir / MANIFEST])
    if summary.exit_code:
        raise SystemExit(summary.exit_code)
