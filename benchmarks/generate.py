"""Generation cost: the collaborative pair per step against one base UNet, and end to end.

    python benchmarks/generate.py [--steps 10] [--resolution 128]

1. Per step (batch 2, as classifier-free guidance runs it): one base UNet forward against one
   forward of the pair (base + geometry clone + 16-style exchange layers), for a small SD-shaped
   UNet on the CPU. The target: the pair costs <= 2.2x one UNet.
2. End to end through the real pipeline (a tiny bundle made by init-model): text encoding,
   sampling, decoding, mesh extraction, GLB export.
3. With CUDA: the SD-2.1-size pair (random weights from SD 2.1's UNet config) at 768 px
   (96 x 96 latents), 25 steps, bf16, SDPA: the target is <= 2.5 s on an H100.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import best_of, machine, table  # noqa: E402
from _sd21 import SD21_UNET  # noqa: E402

import torch  # noqa: E402

CPU_UNET = dict(
    sample_size=16, in_channels=4, out_channels=4, layers_per_block=1, block_out_channels=(64, 128, 256),
    down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=256,
    attention_head_dim=8, norm_num_groups=32, use_linear_projection=True,
)


def per_step(config: dict, latent: int, device: str, dtype, repeats: int) -> tuple[float, float, int]:
    from diffusers import UNet2DConditionModel

    from gimdiff_cli.models.pair import CollaborativeUNet

    base = UNet2DConditionModel(**config).eval()
    pair = CollaborativeUNet.from_base(base, geometry_channels=4).eval()
    if device != "cpu" or dtype != torch.float32:  # (diffusers warns on a no-op .to(dtype))
        pair = pair.to(device, dtype)
    x = torch.randn(2, 4, latent, latent, device=device, dtype=dtype)
    ctx = torch.randn(2, 77, config["cross_attention_dim"], device=device, dtype=dtype)
    t = torch.tensor([500, 500], device=device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def run_base():
        with torch.no_grad():
            base(x, t, ctx)
        sync()

    def run_pair():
        with torch.no_grad():
            pair(x, x, t, ctx)
        sync()

    run_base(), run_pair()
    return best_of(run_base, repeats), best_of(run_pair, repeats), len(pair.communication)


def end_to_end(steps: int, resolution: int) -> dict:
    from exporters.glb import glb_bytes
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.mesh import extract_mesh
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.runtime import open_backend
    from tiny_sd import write_tiny_sd

    with tempfile.TemporaryDirectory() as tmp:
        bundle, _ = init_model(write_tiny_sd(Path(tmp) / "sd", "sd21"), Path(tmp) / "bundle")
        t = time.perf_counter()
        backend = open_backend(bundle, device="cpu")
        load = time.perf_counter() - t
        generate(backend, GenerateRequest(prompt="warm up", steps=1, resolution=resolution))
        result = generate(backend, GenerateRequest(prompt="a red mushroom", steps=steps, resolution=resolution))
        gim = result.gims[0]
        t = time.perf_counter()
        mesh = extract_mesh(gim)
        extract = time.perf_counter() - t
        t = time.perf_counter()
        if mesh.parts:
            glb_bytes(mesh)
        export = time.perf_counter() - t
    return {"load": load, **result.timings, "extract": extract, "export": export}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    print(f"machine: {machine()}; torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    base_s, pair_s, n = per_step(CPU_UNET, args.resolution // 8, "cpu", torch.float32, args.repeats)
    print(table(["device", "UNet", "latent", "batch", "base ms/step", "pair ms/step", "pair / base", "exchange layers"],
                [["cpu", "small SD-shaped (64-128-256)", f"{args.resolution // 8}^2", 2, f"{base_s * 1e3:.1f}",
                  f"{pair_s * 1e3:.1f}", f"{pair_s / base_s:.2f}x", n]]))
    e2e = end_to_end(args.steps, 32)
    print("\nend to end, tiny sd21-shaped bundle, 32 px, "
          f"{args.steps} steps (seconds):\n")
    print(table(list(e2e), [[f"{v:.3f}" for v in e2e.values()]]))
    if not torch.cuda.is_available():
        print("\nCUDA: not available here; the SD-2.1-size measurement needs a GPU.")
        return
    torch.backends.cuda.matmul.allow_tf32 = True
    base_s, pair_s, n = per_step(SD21_UNET, 96, "cuda", torch.bfloat16, args.repeats)
    print(f"\nCUDA {torch.cuda.get_device_name()}: SD-2.1-size at 96x96 latents, batch 2, bf16: base "
          f"{base_s * 1e3:.1f} ms, pair {pair_s * 1e3:.1f} ms ({pair_s / base_s:.2f}x); 25 steps ~ {25 * pair_s:.2f} s "
          f"+ decode")


if __name__ == "__main__":
    main()
