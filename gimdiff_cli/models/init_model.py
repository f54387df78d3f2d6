"""`gimdiff init-model`: a new torch bundle from a local Stable Diffusion folder.

The SD folder gives the frozen base UNet, its VAE (the albedo VAE), text encoder, tokenizer and
scheduler; the geometry branch (an architectural clone) and the geometry VAE are fresh, randomly
initialised (seeded), and the exchange layers are zero, ready for `gimdiff train`. The text encoder
may instead be a sentence-onnx folder (text/encoders.py; the default model's), which needs no
tokenizer folder beside it. Context width,
heads, projection type and prediction type are read from the folder's configs, so SD 1.x- and
SD 2.x-style folders both work; nothing is assumed.
"""

from __future__ import annotations

import json
from pathlib import Path

from gimdiff_cli.errors import InputError

SD_COMPONENTS = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")


def check_sd_folder(sd_dir: Path) -> dict:
    """model_index.json and the five component folders, or InputError naming what is missing."""
    sd_dir = Path(sd_dir)
    index = sd_dir / "model_index.json"
    if not index.is_file():
        raise InputError(f"{index}: missing (want a diffusers-format Stable Diffusion folder)")
    from gimdiff_cli.text.encoders import SENTENCE_KIND, text_kind  # (torch: not at import)

    sentence = (sd_dir / "text_encoder" / "config.json").is_file() and text_kind(sd_dir / "text_encoder") == SENTENCE_KIND
    for name in SD_COMPONENTS:
        if name == "tokenizer" and sentence:
            continue  # the sentence encoder's folder holds its tokenizer
        if not (sd_dir / name).is_dir():
            raise InputError(f"{sd_dir / name}: missing (a Stable Diffusion folder has {', '.join(SD_COMPONENTS)})")
    sched = sd_dir / "scheduler" / "scheduler_config.json"
    if not sched.is_file():
        raise InputError(f"{sched}: missing")
    return json.loads(sched.read_text())


def scheduler_warnings(config: dict) -> list[str]:
    """GIMDiffusion's recipe: zero terminal SNR, v-prediction, trailing timesteps (method notes 3)."""
    out = []
    if config.get("prediction_type", "epsilon") != "v_prediction":
        out.append(f"the base predicts {config.get('prediction_type', 'epsilon')!r}, not v: zero terminal SNR "
                   "needs v-prediction, so sampling uses the base's own (non-zero-SNR) schedule")
    elif not config.get("rescale_betas_zero_snr", False):
        out.append("the base's scheduler is not zero terminal SNR (rescale_betas_zero_snr is off): "
                   "the paper's base is a zero-SNR fine-tune; results may be greyer")
    return out


GEOMETRY_ENCODINGS = ("vae", "patch")


def init_model(sd_dir: Path, out: Path, *, position_channels: int = 4, latent_channels: int = 4,
               geometry_cross_attention: bool = False, seed: int = 0,
               geometry_encoding: str = "vae", geometry_scale: float = 1.0,
               geometry_self_condition: bool = False, geometry_width: int = 1) -> tuple[Path, list[str]]:
    """Build and save the bundle; returns (bundle path, warnings).

    geometry_encoding: "vae" (the paper's: a fresh geometry VAE shaped like the base's, trained by
    a `vae` stage, latent_channels of them, the geometry UNet predicting what the base predicts) or
    "patch" (models/patch_codec.py: lossless space-to-depth patches of the base VAE's factor,
    latent_channels ignored, the geometry UNet predicting the clean sample).
    geometry_scale: the patch codec's scaling_factor (patch values x scale before diffusion; 1 keeps
    them in [-1, 1]); a geometry VAE measures its own scale when trained.
    geometry_self_condition: the geometry branch also reads its previous x0 estimate (models/pair.py;
    patch only: the branch that predicts x0).
    geometry_width: the geometry branch this many times as wide as the base (models/pair.py; 1:
    the paper's architectural clone)."""
    if geometry_encoding not in GEOMETRY_ENCODINGS:
        raise InputError(f"geometry encoding {geometry_encoding!r}: want one of {', '.join(GEOMETRY_ENCODINGS)}")
    if not geometry_scale > 0:
        raise InputError(f"geometry scale {geometry_scale}: want a positive number")
    if geometry_scale != 1.0 and geometry_encoding != "patch":
        raise InputError("a geometry scale is for the patch encoding only (a geometry VAE measures its own)")
    if geometry_self_condition and geometry_encoding != "patch":
        raise InputError("geometry self-conditioning is for the patch encoding only (its branch predicts x0)")
    if int(geometry_width) != geometry_width or geometry_width < 1:
        raise InputError(f"geometry width {geometry_width}: want a whole number >= 1")
    import torch
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    from gimdiff_cli.models.bundle import save_bundle
    from gimdiff_cli.models.geometry_vae import make_geometry_vae, vae_scale_factor
    from gimdiff_cli.models.pair import CollaborativeUNet
    from gimdiff_cli.models.patch_codec import PatchGeometryCodec
    from gimdiff_cli.text.encoders import SENTENCE_KIND, SentenceText, text_kind
    from gimdiff_cli.models.weights import load_weights, read_config

    sd_dir = Path(sd_dir)
    sched = check_sd_folder(sd_dir)
    base = UNet2DConditionModel.from_config(read_config(sd_dir / "unet"))
    load_weights(base, sd_dir / "unet")
    albedo_vae = AutoencoderKL.from_config(read_config(sd_dir / "vae"))
    load_weights(albedo_vae, sd_dir / "vae")
    if text_kind(sd_dir / "text_encoder") == SENTENCE_KIND:
        text = SentenceText(sd_dir / "text_encoder")
    else:
        text_config = {k: v for k, v in read_config(sd_dir / "text_encoder").items() if not k.startswith("_")}
        text = CLIPTextModel(CLIPTextConfig(**text_config))
        load_weights(text, sd_dir / "text_encoder")
        for name in ("vocab.json", "merges.txt"):
            if not (sd_dir / "tokenizer" / name).is_file():
                raise InputError(f"{sd_dir / 'tokenizer' / name}: missing")
    factor = vae_scale_factor(albedo_vae.config)
    torch.manual_seed(seed)  # the fresh geometry branch and VAE are reproducible
    if geometry_encoding == "patch":
        geometry_vae = PatchGeometryCodec(in_channels=position_channels + 1, patch_size=factor,
                                          scaling_factor=float(geometry_scale))
    else:
        geometry_vae = make_geometry_vae(dict(albedo_vae.config), geometry_channels=position_channels,
                                         latent_channels=latent_channels)
    latent_channels = int(geometry_vae.config.latent_channels)
    pair = CollaborativeUNet.from_base(base, geometry_channels=latent_channels,
                                       geometry_cross_attention=geometry_cross_attention,
                                       geometry_self_condition=geometry_self_condition,
                                       geometry_width=int(geometry_width))
    sample = int(base.config.sample_size)
    settings = {
        "source": {"base": str(sd_dir)},
        "geometry": {"azimuth": "cossin", "position_channels": position_channels},
        "latents": {"albedo_channels": int(base.config.in_channels), "geometry_channels": latent_channels,
                    "vae_scale_factor": factor,
                    **({"geometry_prediction": "sample"} if geometry_encoding == "patch" else {})},
        "defaults": {"resolution": sample * factor, "steps": 25, "guidance": 7.5, "guidance_rescale": 0.7,
                     "sampler": "dpmpp_2m"},
        "trained": False,
    }
    path = save_bundle(out, pair=pair, albedo_vae=albedo_vae, geometry_vae=geometry_vae, text_model=text,
                       tokenizer_dir=sd_dir / "tokenizer", scheduler_config=sched, settings=settings)
    return path, scheduler_warnings(sched)
