"""Batched generation: many prompts through the embedded default model, one at a time against batched.

    python benchmarks/generate_batch.py [--prompts 16] [--steps 25] [--batch-sizes 1,4,8,16]

1. End to end, as a user runs it: `gimdiff generate PROMPT -o X.glb` once per prompt (a process,
   imports and a model load each), against `gimdiff generate --prompts FILE -o DIR --batch-size B`
   (one process, one model load, B prompts per sampler batch, each mesh extracted and written).
2. The model alone (`Model.generate_batch`, no meshing): seconds per prompt of text encoding,
   sampling and decoding at each batch size, after a warm-up.

Prints Markdown tables for docs/benchmarks.md, with the machine and its load average: numbers from
one run compare with each other, not with another machine's (or another load's).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine, table  # noqa: E402

PROMPTS = [  # the default model's twelve kinds of object, in several colours
    "a red mushroom with white spots", "a wooden chair", "a blue mug", "a desk lamp", "a tall green tree",
    "a snowman with a carrot nose", "a red rocket", "a yellow car", "a small house with a red roof",
    "a wooden barrel", "a green glass bottle", "a round wooden table", "a white mug with a handle",
    "a brown mushroom", "a blue car", "a pine tree",
]


def cli(*args, cwd: Path) -> float:
    """Run `gimdiff ARGS` in a fresh process -> wall seconds, process start to exit."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("GIMDIFF_MODEL", None)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "gimdiff_cli", *map(str, args)], cwd=cwd, env=env, check=True,
                   capture_output=True, timeout=3600)
    return time.perf_counter() - start


def end_to_end(prompts: list[str], steps: int, sizes: list[int], tmp: Path) -> list[list]:
    """Rows of table 1: how, batch size, total s, s per prompt, speed-up against one process each."""
    file = tmp / "prompts.txt"
    file.write_text("\n".join(prompts) + "\n")
    each = sum(cli("generate", p, "-o", tmp / f"one_{k}.glb", "--steps", steps, cwd=tmp) for k, p in enumerate(prompts))
    rows = [["`gimdiff generate PROMPT`, one process per prompt", 1, f"{each:.1f}", f"{each / len(prompts):.2f}",
             "1.00x"]]
    for size in sizes:
        t = cli("generate", "--prompts", file, "-o", tmp / f"batch_{size}", "--steps", steps, "--batch-size", size,
                cwd=tmp)
        rows.append(["`gimdiff generate --prompts`, one process", size, f"{t:.1f}", f"{t / len(prompts):.2f}",
                     f"{each / t:.2f}x"])
    return rows


def model_alone(prompts: list[str], steps: int, sizes: list[int]) -> list[list]:
    """Rows of table 2: batch size, s per prompt for text + sampling + decoding, speed-up against batch 1."""
    import gimdiff_cli

    model = gimdiff_cli.open_model()
    model.generate_batch(prompts[:2], steps=2)  # warm-up: onnxruntime's first runs allocate
    seconds = {}
    for size in sizes:
        start = time.perf_counter()
        model.generate_batch(prompts, steps=steps, batch_size=size)
        seconds[size] = (time.perf_counter() - start) / len(prompts)
    base = seconds.get(1, seconds[sizes[0]])
    return [[size, f"{s:.3f}", f"{base / s:.2f}x"] for size, s in seconds.items()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--prompts", type=int, default=16, help="How many prompts (cycling through the list).")
    parser.add_argument("--steps", type=int, default=25, help="Sampling steps (the default model's default: 25).")
    parser.add_argument("--batch-sizes", default="1,4,8,16")
    args = parser.parse_args()
    prompts = [PROMPTS[k % len(PROMPTS)] for k in range(args.prompts)]
    sizes = [int(s) for s in args.batch_sizes.split(",")]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{machine()}; load average {load:.2f} at the start; {len(prompts)} prompts, {args.steps} steps, "
          f"GIMDIFF_ORT_THREADS={os.environ.get('GIMDIFF_ORT_THREADS', 'unset')}\n")
    with tempfile.TemporaryDirectory() as tmp:
        print(table(["how", "batch size", "total s", "s per prompt", "speed-up"],
                    end_to_end(prompts, args.steps, sizes, Path(tmp))))
    print()
    print(table(["batch size", "model s per prompt (text + sampling + decode)", "speed-up"],
                model_alone(prompts, args.steps, sizes)))
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end" if hasattr(os, "getloadavg") else "")


if __name__ == "__main__":
    main()
