"""The ONNX backend: an ONNX bundle (exporters/onnx.py, docs/onnx.md) on onnxruntime, without torch.

numpy, onnxruntime and tokenizers only: nothing here imports torch or transformers, so a machine
with the base install generates from an exported bundle. Same interface as TorchBackend
(runtime/__init__.py); arrays are numpy, the sampler state float32 whatever the graphs' dtype.

Execution provider: CUDA when onnxruntime offers it (and `device` allows), else CPU; `device`
names the one the sessions really got. CPU session defaults (measured on the 2-core development
machine, docs/onnx.md): all graph optimisations, sequential execution, intra-op threads = one
per physical core ($GIMDIFF_ORT_THREADS), inter-op threads 1, no spin-waiting between runs
($GIMDIFF_ORT_SPINNING=1 turns it on).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.runtime.noise import initial_noise
from gimdiff_cli.runtime.onnx_session import CPU, CUDA, open_session, pick_providers

DTYPES = {"float32": np.float32, "float16": np.float16}


def _clip_tokenizer(tok_file: Path):
    from tokenizers import Tokenizer

    if not tok_file.is_file():
        raise InputError(f"{tok_file}: missing")
    try:
        return Tokenizer.from_file(str(tok_file))
    except Exception as e:  # tokenizers raises plain Exception on bad JSON
        raise InputError(f"{tok_file}: not a tokenizers file ({e})") from None


class OnnxBackend:
    """An ONNX bundle's graphs as onnxruntime sessions, behind the backend interface."""

    def __init__(self, path: Path, index: dict, text, pair, albedo, geometry, tokenizer, provider: str) -> None:
        self.path = Path(path)
        self.settings = index
        self.onnx = index["onnx"]
        self._text, self._pair, self._albedo, self._geometry = text, pair, albedo, geometry
        self._tokenizer = tokenizer
        self.provider = provider
        self.device = f"onnxruntime {provider}"
        latents = index["latents"]
        self.albedo_channels = int(latents["albedo_channels"])
        self.geometry_channels = int(latents["geometry_channels"])
        self.scale_factor = int(latents["vae_scale_factor"])
        self.latent_multiple = int(self.onnx.get("latent_multiple", 1))
        # a self-conditioned pair's graph takes the geometry branch's previous prediction (exporters/onnx.py);
        # `self_conditioned` is what generate reads (False feeds zeros at every step), the graph's need stays
        self._takes_condition = "geometry_condition" in {i.name for i in pair.get_inputs()}
        self.self_conditioned = self._takes_condition
        graphs = self.onnx["graphs"]
        self._dtypes = {name: DTYPES[g["dtype"]] for name, g in graphs.items()}
        sched = self.path / index["components"]["scheduler"] / "scheduler_config.json"
        if not sched.is_file():
            raise InputError(f"{sched}: missing")
        self.scheduler_config = json.loads(sched.read_text(encoding="utf-8"))

    @classmethod
    def open(cls, path: str | os.PathLike, device: str = "auto", dtype: str = "auto",
             threads: int | None = None) -> "OnnxBackend":
        import onnxruntime as ort

        from gimdiff_cli.bundle_index import INDEX, read_index
        from gimdiff_cli.text.sentence import KIND as SENTENCE_KIND, SentenceEncoder, folder_kind

        path = Path(path)
        index = read_index(path)
        if index.get("backend") != "onnx" or not isinstance(index.get("onnx"), dict):
            raise InputError(f"{path / INDEX}: not an ONNX bundle (export one with `gimdiff export`)")
        info = index["onnx"]
        graphs = info.get("graphs")
        if info.get("dtype") not in DTYPES or not isinstance(graphs, dict) or \
                any(not isinstance(g, dict) or g.get("dtype") not in DTYPES or "file" not in g for g in graphs.values()):
            raise InputError(f"{path / INDEX}: the onnx section needs a dtype (float32 or float16) and graphs, each "
                             "with a file and a dtype")
        if dtype not in ("auto", info["dtype"], {"float32": "fp32", "float16": "fp16"}[info["dtype"]]):
            raise InputError(f"--dtype {dtype}: this ONNX bundle is {info['dtype']} (re-export it, with --fp16 "
                             "for float16)")
        providers = pick_providers(device, ort.get_available_providers())
        sessions = {}
        text_dir = path / index["components"]["text_encoder"]
        sentence = folder_kind(text_dir) == SENTENCE_KIND
        if sentence:  # the default model's encoder: its own ONNX folder, tokenizer inside
            sessions["text_encoder"] = SentenceEncoder(text_dir, threads=threads)
        for name in ("pair", "albedo_vae", "geometry_vae") if sentence else ("text_encoder", "pair", "albedo_vae",
                                                                              "geometry_vae"):
            graph = graphs.get(name)
            if graph is None:
                raise InputError(f"{path / INDEX}: lists no {name} graph")
            f = path / graph["file"]
            if not f.is_file():
                raise InputError(f"{f}: missing ({name} graph of {path / INDEX})")
            if graph.get("external_data") and not (f.parent / graph["external_data"]).is_file():
                raise InputError(f"{f.parent / graph['external_data']}: missing (the weights of {f.name})")
            try:
                sessions[name] = open_session(f, providers, threads, external_data=bool(graph.get("external_data")))
            except InputError:  # a bad $GIMDIFF_ORT_* setting says so itself
                raise
            except Exception as e:  # onnxruntime raises its own exception types, one per failure kind
                raise InputError(f"{f}: onnxruntime cannot load it ({str(e).splitlines()[0][:300]})") from None
        tokenizer = None if sentence else _clip_tokenizer(path / info.get("tokenizer", "tokenizer/tokenizer.json"))
        provider = sessions["pair"].get_providers()[0]  # what it got: CUDA may have fallen back to CPU
        return cls(path, index, sessions["text_encoder"], sessions["pair"], sessions["albedo_vae"],
                   sessions["geometry_vae"], tokenizer, provider)

    def encode_text(self, prompts: list[str]) -> np.ndarray:
        """prompts -> (B, tokens, D) embeddings (CLIP: 77 tokens), in the pair's input dtype."""
        if self._tokenizer is None:  # a SentenceEncoder
            return self._text.encode(list(prompts)).astype(self._dtypes["pair"], copy=False)
        ids = np.array([e.ids for e in self._tokenizer.encode_batch(list(prompts))], dtype=np.int64)
        (hidden,) = self._text.run(None, {"input_ids": ids})
        return hidden.astype(self._dtypes["pair"], copy=False)

    def initial_noise(self, shape: tuple[int, ...], seed: int) -> np.ndarray:
        """N(0, I) float32 from runtime/noise.py (the torch backend draws the same)."""
        h, w = shape[-2:]
        m = self.latent_multiple
        if h % m or w % m:
            raise InputError(f"{self.path}: this ONNX export needs latents in multiples of {m} pixels, got "
                             f"{h} x {w}: use a resolution that is a multiple of {m * self.scale_factor}")
        return initial_noise(shape, seed)

    def attach_style(self, *args, **kwargs):
        raise InputError(f"{self.path}: IP-Adapter styles need the torch backend (a torch bundle)")

    def pair(self, x: np.ndarray, t: int, context: np.ndarray, geometry_condition: np.ndarray | None = None) -> np.ndarray:
        """x (B, C_a + C_g, h, w), context (B, 77, D) -> float32 prediction like x. geometry_condition:
        a self-conditioned pair's previous geometry prediction, (B, C_g, h, w) (None: zeros)."""
        if isinstance(context, tuple):
            raise InputError(f"{self.path}: IP-Adapter styles need the torch backend (a torch bundle)")
        dt = self._dtypes["pair"]
        a, g = x[:, : self.albedo_channels], x[:, self.albedo_channels:]
        feed = {
            "sample_albedo": np.ascontiguousarray(a, dtype=dt),
            "sample_geometry": np.ascontiguousarray(g, dtype=dt),
            "timestep": np.full((x.shape[0],), int(t), dtype=np.int64),
            "encoder_hidden_states": np.ascontiguousarray(context, dtype=dt),
        }
        if self._takes_condition:
            feed["geometry_condition"] = (np.zeros_like(feed["sample_geometry"]) if geometry_condition is None
                                          else np.ascontiguousarray(geometry_condition, dtype=dt))
        pa, pg = self._pair.run(None, feed)
        return np.concatenate([pa, pg], axis=1).astype(np.float32, copy=False)

    def decode(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> albedo (B, H, W, 3) uint8 and geometry (B, H, W, G + 1) float32, as TorchBackend.decode."""
        a, g = x[:, : self.albedo_channels], x[:, self.albedo_channels:]
        out = []
        for name, session, latent in (("albedo_vae", self._albedo, a), ("geometry_vae", self._geometry, g)):
            (image,) = session.run(None, {"latent": np.ascontiguousarray(latent, dtype=self._dtypes[name])})
            out.append(image.astype(np.float32, copy=False).transpose(0, 2, 3, 1))
        albedo = np.clip((out[0] + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)
        return albedo, np.ascontiguousarray(out[1], dtype=np.float32)
