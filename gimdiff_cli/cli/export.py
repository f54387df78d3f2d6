"""`gimdiff export`: a torch bundle -> an ONNX bundle that runs without torch (docs/onnx.md)."""

from __future__ import annotations

import time

import click

from gimdiff_cli.cli._output import message, written


@click.command()
@click.argument("bundle", type=click.Path(exists=True, file_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False), help="The ONNX bundle folder to write.")
@click.option("--fp16", is_flag=True, help="float16 weights and compute in the pair and decoders (for GPUs).")
@click.option("--opset", default=17, show_default=True, type=click.IntRange(14, 20), help="ONNX opset.")
def export(bundle: str, output: str, fp16: bool, opset: int) -> None:
    """Export the torch BUNDLE's networks to ONNX graphs, checked against torch on random inputs,
    with a torch-free tokenizer: `gimdiff generate --model OUTPUT` then runs on onnxruntime."""
    from exporters.onnx import OnnxCheckError, export_onnx
    from gimdiff_cli.errors import InputError

    start = time.perf_counter()
    try:
        result = export_onnx(bundle, output, fp16=fp16, opset=opset, progress=message)
    except OnnxCheckError as e:
        raise InputError(f"{bundle}: export check failed: {e}") from None
    message(f"ONNX bundle ({result.dtype}, opset {result.opset}) written to {result.path} "
            f"({time.perf_counter() - start:.1f} s)")
    written([result.path])
