"""ONNX backend against torch: the pair per step and `gimdiff generate` as a whole process, on CPU.

    python benchmarks/onnx.py [--steps 10] [--repeats 7] [--keep DIR]

The bundle (benchmarks/_tiny.py: UNet (64, 128) with cross-attention at both levels, VAE factor 2,
64 px, so 32 x 32 latents) is made by init-model and exported by `exporters.onnx` once (kept in
--keep DIR when given, and reused from there).

1. Per step: one pair forward at batch 2 (as classifier-free guidance runs it), torch eager
   (no_grad) against onnxruntime with the backend's session options, at 1 and at all threads.
2. Session options for onnxruntime (the sweep behind the backend's defaults): intra-op threads,
   inter-op threads with parallel execution, graph optimisation level, thread spinning.
3. Whole process: `python -m gimdiff_cli generate` on each bundle, from process start to the GLB
   written (its mtime), best of --repeats, the two bundles taking turns.
Measurements alternate between the candidates round by round and keep each one's best, so a busy
machine slows all of them alike rather than whichever ran last.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def build(folder: Path) -> tuple[Path, Path]:
    """(torch bundle, ONNX bundle) in `folder`, made once."""
    from _tiny import write_bench_sd

    torch_bundle, onnx_bundle = folder / "bundle", folder / "onnx"
    if not (torch_bundle / "gimdiff_bundle.json").is_file():
        from gimdiff_cli.models.init_model import init_model

        init_model(write_bench_sd(folder / "sd"), torch_bundle)
    if not (onnx_bundle / "gimdiff_bundle.json").is_file():
        from exporters.onnx import export_onnx

        export_onnx(torch_bundle, onnx_bundle, progress=lambda line: print(f"  {line}", file=sys.stderr))
    return torch_bundle, onnx_bundle


def interleaved(candidates: dict, rounds: int) -> dict:
    """name -> best seconds of `rounds` calls, calling the candidates in turn each round."""
    best = dict.fromkeys(candidates, float("inf"))
    for fn in candidates.values():
        fn()  # warm up
    for _ in range(rounds):
        for name, fn in candidates.items():
            t = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def pair_inputs(onnx_bundle: Path) -> dict:
    import json

    index = json.loads((onnx_bundle / "gimdiff_bundle.json").read_text())
    latent = index["defaults"]["resolution"] // index["latents"]["vae_scale_factor"]
    rng = np.random.default_rng(0)
    return {"sample_albedo": rng.standard_normal((2, 4, latent, latent), dtype=np.float32),
            "sample_geometry": rng.standard_normal((2, 4, latent, latent), dtype=np.float32),
            "timestep": np.array([500, 500], np.int64),
            "encoder_hidden_states": rng.standard_normal((2, 77, index["onnx"]["text_width"]), dtype=np.float32)}


def ort_session(onnx_bundle: Path, **settings):
    """The backend's session (its defaults), with `settings` overriding attributes or config entries."""
    import onnxruntime as ort

    from gimdiff_cli.runtime.onnx_session import session_options

    options = session_options(settings.pop("intra_op_num_threads", None), settings.pop("spinning", False))
    for key, value in settings.items():
        setattr(options, key, value)
    return ort.InferenceSession(str(onnx_bundle / "pair" / "model.onnx"), options, providers=["CPUExecutionProvider"])


def per_step(torch_bundle: Path, onnx_bundle: Path, rounds: int) -> list[list]:
    import torch

    from gimdiff_cli.models.bundle import load_bundle

    feeds = pair_inputs(onnx_bundle)
    pair = load_bundle(torch_bundle).pair
    args = [torch.from_numpy(v) for v in feeds.values()]
    rows = []
    for threads in (1, os.cpu_count()):
        torch.set_num_threads(threads)
        session = ort_session(onnx_bundle, intra_op_num_threads=threads)

        def run_torch():
            with torch.no_grad():
                pair(*args)

        best = interleaved({"torch": run_torch, "ort": lambda: session.run(None, feeds)}, rounds)
        rows.append([threads, f"{best['torch'] * 1e3:.1f}", f"{best['ort'] * 1e3:.1f}",
                     f"{best['torch'] / best['ort']:.2f}x"])
    return rows


def sweep(onnx_bundle: Path, rounds: int) -> list[list]:
    import onnxruntime as ort

    level, mode = ort.GraphOptimizationLevel, ort.ExecutionMode
    n = os.cpu_count()
    variants = {
        f"defaults (intra {n}, sequential, all optimisations, no spinning)": {},
        "intra-op 1 thread": {"intra_op_num_threads": 1},
        "spinning on": {"spinning": True},
        f"parallel execution, inter-op {n}": {"execution_mode": mode.ORT_PARALLEL, "inter_op_num_threads": n},
        "extended optimisations": {"graph_optimization_level": level.ORT_ENABLE_EXTENDED},
        "basic optimisations": {"graph_optimization_level": level.ORT_ENABLE_BASIC},
        "no optimisations": {"graph_optimization_level": level.ORT_DISABLE_ALL},
    }
    feeds = pair_inputs(onnx_bundle)
    sessions, loads = {}, dict.fromkeys(variants, float("inf"))
    for _ in range(3):  # session creation (graph optimisation included), best of 3 in turns
        for name, settings in variants.items():
            t = time.perf_counter()
            sessions[name] = ort_session(onnx_bundle, **dict(settings))
            loads[name] = min(loads[name], time.perf_counter() - t)
    best = interleaved({name: (lambda s=s: s.run(None, feeds)) for name, s in sessions.items()}, rounds)
    ref = best[next(iter(variants))]
    return [[name, f"{loads[name] * 1e3:.0f}", f"{best[name] * 1e3:.1f}", f"{best[name] / ref:.2f}"] for name in variants]


def whole_process(torch_bundle: Path, onnx_bundle: Path, steps: int, rounds: int, threads: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(threads), "GIMDIFF_ORT_THREADS": str(threads)}
    env.pop("GIMDIFF_DEBUG", None)
    out_dir = Path(tempfile.mkdtemp(prefix="gimdiff-bench-"))

    def run(bundle: Path):
        out = out_dir / f"{bundle.name}.glb"
        out.unlink(missing_ok=True)
        start = time.time()
        proc = subprocess.run([sys.executable, "-m", "gimdiff_cli", "generate", "a red mushroom", "--model", str(bundle),
                               "-o", str(out), "--steps", str(steps), "--seed", "1"],
                              capture_output=True, text=True, env=env, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"generate on {bundle} failed: {proc.stderr[-500:]}")
        return os.stat(out).st_mtime_ns / 1e9 - start

    best = {"torch": float("inf"), "onnx": float("inf")}
    run(torch_bundle), run(onnx_bundle)  # warm the file cache
    for _ in range(rounds):
        best["torch"] = min(best["torch"], run(torch_bundle))
        best["onnx"] = min(best["onnx"], run(onnx_bundle))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--keep", type=Path, help="Build (or reuse) the bundles in this folder.")
    args = ap.parse_args()
    import onnxruntime as ort
    import torch

    folder = args.keep or Path(tempfile.mkdtemp(prefix="gimdiff-onnx-bench-"))
    folder.mkdir(parents=True, exist_ok=True)
    torch_bundle, onnx_bundle = build(folder)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {machine()}; torch {torch.__version__}, onnxruntime {ort.__version__} "
          f"(providers {', '.join(ort.get_available_providers())}); load average at start {load:.1f}\n")
    print("pair per step, batch 2, 32x32 latents (ms, best of rounds):\n")
    print(table(["threads", "torch eager ms", "onnxruntime ms", "torch / ort"], per_step(torch_bundle, onnx_bundle,
                                                                                      args.repeats * 2)))
    print("\nonnxruntime session options, pair per step (ms; relative to the defaults):\n")
    print(table(["setting", "session load ms", "step ms", "relative"], sweep(onnx_bundle, args.repeats * 2)))
    n = os.cpu_count()
    rows = []
    for threads in (1, n):
        best = whole_process(torch_bundle, onnx_bundle, args.steps, max(1, args.repeats // 2), threads)
        rows.append([threads, f"{best['torch']:.2f}", f"{best['onnx']:.2f}", f"{best['torch'] / best['onnx']:.2f}x"])
    print(f"\n`gimdiff generate` process, start to GLB written, {args.steps} steps at 64 px (s):\n")
    print(table(["threads", "torch bundle s", "ONNX bundle s", "torch / onnx"], rows))


if __name__ == "__main__":
    main()
