"""Training checkpoints: folders written atomically, weights in safetensors, state without pickles.

    RUN_DIR/checkpoints/step_00001000/
      weights.safetensors   every module the run's stages train (`geometry_vae.*`, `pair.geometry.*`,
                            `pair.communication.*`, `pair.base.*`), float32 as trained
      state.pt              torch.save of tensors and plain containers only, so that
                            `torch.load(path, weights_only=True)` reads it: step, stage, optimizer,
                            EMA shadow, LR schedule, RNG states, geometry-VAE latent scale, the config
      meta.json             the same facts for people: step, stage, kind, time, per-rank fingerprints

A checkpoint is written into a hidden temporary folder, each file flushed to disk, and renamed
into place: a folder named `step_*` is always complete, so `kill -9` at any moment leaves either
the previous checkpoint or the new one. The newest `keep` are kept.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import torch

from exporters.atomic import replace_folder

FORMAT = "gimdiff.train_state/1"
FOLDER = "checkpoints"


def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(run_dir: Path, step: int, weights: dict[str, torch.Tensor], state: dict, meta: dict,
                    keep: int = 2) -> Path:
    """Write RUN_DIR/checkpoints/step_NNNNNNNN atomically, then delete all but the newest `keep`."""
    import io

    from safetensors.torch import save

    root = Path(run_dir) / FOLDER
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:08d}"
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.{os.getpid()}-", dir=root))
    try:
        tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in weights.items()}
        _fsync_write(tmp / "weights.safetensors", save(tensors, metadata={"format": "pt", "step": str(step)}))
        buf = io.BytesIO()
        torch.save({"format": FORMAT, **state}, buf)
        _fsync_write(tmp / "state.pt", buf.getvalue())
        _fsync_write(tmp / "meta.json", json.dumps({"format": FORMAT, "step": step, "written": time.time(), **meta},
                                                   indent=2, sort_keys=True).encode())
        replace_folder(tmp, final)  # the same step again (a rerun after a resume) is replaced whole
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for stale in checkpoints(run_dir)[:-keep]:
        shutil.rmtree(stale, ignore_errors=True)
    return final


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def checkpoints(run_dir: Path) -> list[Path]:
    """Complete checkpoint folders, oldest first."""
    root = Path(run_dir) / FOLDER
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_") and p.name[5:].isdigit()]
    return sorted(found, key=step_of)


def step_of(path: Path) -> int:
    """The optimiser step of a checkpoint folder (its name)."""
    return int(Path(path).name[5:])


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = checkpoints(run_dir)
    return found[-1] if found else None


def remove_temporaries(run_dir: Path) -> None:
    """Hidden half-written folders that a killed writer left (call only while no one writes)."""
    root = Path(run_dir) / FOLDER
    if root.is_dir():
        for p in root.iterdir():
            if p.name.startswith(".") and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> tuple[dict[str, torch.Tensor], dict]:
    """(weights, state) of a checkpoint folder; state is read with weights_only=True."""
    from safetensors.torch import load_file

    from gimdiff_cli.errors import InputError

    path = Path(path)
    for name in ("weights.safetensors", "state.pt"):
        if not (path / name).is_file():
            raise InputError(f"{path / name}: missing (not a gimdiff training checkpoint)")
    weights = load_file(str(path / "weights.safetensors"), device=str(device))
    state = torch.load(path / "state.pt", map_location=device, weights_only=True)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise InputError(f"{path / 'state.pt'}: format {state.get('format') if isinstance(state, dict) else None!r}, "
                         f"want {FORMAT!r}")
    return weights, state


def rng_state() -> dict:
    """The global torch RNG states (the loop draws nothing from them; kept for modules that might)."""
    out = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state()
    return out


def set_rng_state(state: dict) -> None:
    if "torch" in state:
        torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"].cpu())


def write_bundle(path: Path, models, stages_cfg, seed: int, checkpoint: dict | None = None) -> Path:
    """The trained model as a bundle that `gimdiff generate --model` reads: the start bundle's
    settings with "trained": true, the default resolution the pair last trained at, and a
    "training" summary (holding the start bundle's own as "start_bundle_training", if it has
    one). `models` is a stages.Models; `stages_cfg` the config's stages; `checkpoint`: where a
    bundle made from a checkpoint was cut (train/snapshot.py), kept as "training.checkpoint"."""
    from gimdiff_cli.bundle_index import bundle_settings
    from gimdiff_cli.models.bundle import save_bundle

    keep = bundle_settings(models.index)
    defaults = dict(keep.get("defaults", {}))
    pair_stages = [s for s in stages_cfg if s.kind == "pair"]
    if pair_stages:
        defaults["resolution"] = pair_stages[-1].resolution
    # A start bundle that was itself trained keeps its history: a fine-tune's summary says what it
    # was fine-tuned from, down to the first run.
    earlier = {"start_bundle_training": keep["training"]} if "training" in keep else {}
    settings = {**keep, "defaults": defaults, "trained": True,
                "training": {"start_bundle": str(models.bundle), **earlier, "seed": seed,
                             "total_steps": sum(s.steps for s in stages_cfg),
                             "stages": [{"kind": s.kind, "resolution": s.resolution, "steps": s.steps,
                                         "batch_size": s.batch_size,
                                         **({"geometry_head": s.geometry_head} if s.geometry_head else {}),
                                         **({"decoder_only": True} if s.decoder_only else {}),
                                         **({"bleed_target": True} if s.bleed_target else {})}
                                        for s in stages_cfg],
                             **({"checkpoint": checkpoint} if checkpoint else {})}}
    return save_bundle(path, pair=models.pair, albedo_vae=models.albedo_vae, geometry_vae=models.geometry_vae,
                       text_model=getattr(models.text, "model", models.text),  # CLIPText.model, or a SentenceText
                       tokenizer_dir=models.bundle / models.index["components"]["tokenizer"],
                       scheduler_config=models.scheduler_config, settings=settings)


def fingerprint(params: list[torch.Tensor]) -> str:
    """A digest of the trained weights: equal on every rank, or the ranks have diverged."""
    import hashlib

    with torch.no_grad():
        sums = torch.stack([torch.stack([p.double().sum(), p.double().square().sum()]) for p in params])
    return hashlib.sha256(sums.cpu().numpy().tobytes()).hexdigest()[:16]


def append_row(path: Path, row: dict) -> None:
    """Append one JSON line with a single write, so that a killed run never leaves half a line."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, (json.dumps(row) + "\n").encode())
    finally:
        os.close(fd)


def truncate_rows(path: Path, step: int) -> None:
    """Drop the rows a killed run logged after its last checkpoint, so the file reads as one run."""
    if not Path(path).is_file():
        return
    from exporters.atomic import atomic_write_bytes

    rows = [line for line in Path(path).read_text().splitlines() if line.strip() and json.loads(line)["step"] <= step]
    atomic_write_bytes(path, "".join(r + "\n" for r in rows).encode())
