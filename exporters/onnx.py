"""Torch bundle -> ONNX bundle: the graphs onnxruntime runs without torch (docs/onnx.md).

    ONNX_BUNDLE/
      gimdiff_bundle.json          the torch bundle's index and settings, "backend": "onnx", and an
                                   "onnx" section (opset, dtypes, graph inputs/outputs, check errors)
      text_encoder/model.onnx      input_ids (B, 77) int64 -> last_hidden_state (B, 77, D)
      pair/model.onnx              the CollaborativeUNet as one graph (below)
      albedo_vae/decoder.onnx      latent (B, C_a, h, w) -> image (B, 3, H, W), 1/scaling_factor and
      geometry_vae/decoder.onnx    latent (B, C_g, h, w) -> image (B, G + 1, H, W)   shift in the graph
      tokenizer/tokenizer.json     a `tokenizers` CLIP BPE pipeline: lowercase, pad/cut to 77 tokens
      scheduler/scheduler_config.json

| pair input / output     | shape                         | dtype          |
|-------------------------|-------------------------------|----------------|
| `sample_albedo`         | (B, C_a, h, w)                | float32/16     |
| `sample_geometry`       | (B, C_g, h, w)                | float32/16     |
| `timestep`              | (B,)                          | int64          |
| `encoder_hidden_states` | (B, 77, D)                    | float32/16     |
| `geometry_condition`    | (B, C_g, h, w), self-conditioned pairs only (models/pair.py) | float32/16 |
| `pred_albedo`, `pred_geometry` | like the samples       | float32/16     |

B, h and w are dynamic; h and w must be multiples of `latent_multiple` (2 ** the UNet's number of
upsamplers: the torch forward handles other sizes with `upsample_size`, which a traced graph
freezes). Every graph is checked against the float32 torch modules on random inputs at two
shapes; the maximum absolute errors go to the progress callback and into the index.

Weights stay inside each .onnx file while a graph's initialisers total at most
`EXTERNAL_DATA_THRESHOLD` bytes (protobuf cannot serialise a message over 2 GiB); above it they go
to one side file, `<graph>.onnx.data`, beside the graph (an SD 1.x/2.x pair in float32 is ~7 GB).
torch is imported only inside the functions here; `import exporters` stays torch-free.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from exporters.atomic import atomic_write_bytes, replace_folder
from gimdiff_cli.errors import InputError

OPSET = 17
MAX_LENGTH = 77
EXTERNAL_DATA_THRESHOLD = 1536 * 2**20  # 1.5 GiB of weights: below the 2 GiB protobuf limit with room for the graph
TOLERANCE = {"float32": 1e-3, "float16": 5e-2}  # max abs error / max(1, max |reference|) that passes the check
TEXT_INPUTS, TEXT_OUTPUTS = ("input_ids",), ("last_hidden_state",)
PAIR_INPUTS = ("sample_albedo", "sample_geometry", "timestep", "encoder_hidden_states")
SELF_CONDITION_INPUT = "geometry_condition"  # a self-conditioned pair's fifth input (models/pair.py)
PAIR_OUTPUTS = ("pred_albedo", "pred_geometry")
DECODER_INPUTS, DECODER_OUTPUTS = ("latent",), ("image",)
# Prompts the export checks the tokenizer with against transformers' CLIPTokenizer.
CHECK_PROMPTS = ("", "a red mushroom", "A Red MUSHROOM, on a log!", "it's a chair -- isn't it?",
                 "  spaced\tout\n words ", "café déjà vu", "<|endoftext|> special",
                 " ".join(["long"] * 100))

Progress = Callable[[str], None]


class OnnxCheckError(ValueError):
    """An exported graph disagrees with its torch module beyond the tolerance."""


@dataclass
class GraphCheck:
    """One graph's check against torch: the worst output over all checked shapes."""

    graph: str
    shapes: list[str]
    max_abs_error: float
    max_abs_reference: float
    tolerance: float

    @property
    def passed(self) -> bool:
        return self.max_abs_error <= self.tolerance * max(1.0, self.max_abs_reference)


@dataclass
class OnnxExport:
    path: Path
    dtype: str
    opset: int
    checks: list[GraphCheck] = field(default_factory=list)


# -- the tokenizer -------------------------------------------------------------------------------

def _special_tokens(tokenizer_dir: Path) -> dict[str, str]:
    """bos/eos/unk/pad as transformers reads them: defaults, tokenizer_config.json, then
    special_tokens_map.json on top (values may be strings or {"content": ...} dicts)."""
    tokens = {"bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "unk_token": "<|endoftext|>",
              "pad_token": "<|endoftext|>"}
    for name in ("tokenizer_config.json", "special_tokens_map.json"):
        f = tokenizer_dir / name
        if not f.is_file():
            continue
        try:
            config = json.loads(f.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(f"{f}: not valid JSON ({e})") from None
        for key in tokens:
            value = config.get(key)
            if isinstance(value, dict):
                value = value.get("content")
            if isinstance(value, str):
                tokens[key] = value
    return tokens


def clip_tokenizer(tokenizer_dir: str | os.PathLike, max_length: int = MAX_LENGTH):
    """A `tokenizers.Tokenizer` equal to transformers' CLIPTokenizer (transformers 5, which is itself
    a `tokenizers` pipeline) over vocab.json + merges.txt, with SD's call baked in: truncation to
    `max_length` (bos and eos included) and padding to `max_length` with the pad token.

    Pipeline (transformers' models/clip/tokenization_clip.py): NFC, whitespace runs -> one space,
    lowercase; split on CLIP's regex (contractions, letter runs, single digits, other symbol runs),
    byte-level mapping; BPE with the `</w>` end-of-word suffix; <|startoftext|> ... <|endoftext|>.
    """
    from tokenizers import AddedToken, Regex, Tokenizer, decoders, normalizers, pre_tokenizers, processors
    from tokenizers.models import BPE

    tokenizer_dir = Path(tokenizer_dir)
    for name in ("vocab.json", "merges.txt"):
        if not (tokenizer_dir / name).is_file():
            raise InputError(f"{tokenizer_dir / name}: missing")
    vocab, merges = BPE.read_file(str(tokenizer_dir / "vocab.json"), str(tokenizer_dir / "merges.txt"))
    special = _special_tokens(tokenizer_dir)
    for key, token in special.items():
        if token not in vocab:
            raise InputError(f"{tokenizer_dir / 'vocab.json'}: has no {key} {token!r}")
    tok = Tokenizer(BPE(vocab=vocab, merges=merges, dropout=None, continuing_subword_prefix="",
                        end_of_word_suffix="</w>", fuse_unk=False, unk_token=special["unk_token"]))
    tok.normalizer = normalizers.Sequence([normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "),
                                           normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|"""
                                   r"""[^\s\p{L}\p{N}]+"""), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False),
    ])
    tok.decoder = decoders.ByteLevel()
    names = list(dict.fromkeys(special[k] for k in ("bos_token", "eos_token", "unk_token", "pad_token")))
    tok.add_special_tokens([AddedToken(t, normalized=False, special=True) for t in names])
    bos, eos, pad = special["bos_token"], special["eos_token"], special["pad_token"]
    tok.post_processor = processors.RobertaProcessing((eos, vocab[eos]), (bos, vocab[bos]),
                                                      trim_offsets=False, add_prefix_space=False)
    tok.enable_truncation(max_length=max_length)
    tok.enable_padding(length=max_length, pad_id=vocab[pad], pad_token=pad)
    return tok


def clip_tokenizer_json(tokenizer_dir: str | os.PathLike, max_length: int = MAX_LENGTH) -> str:
    """`clip_tokenizer` as tokenizer.json text (what `tokenizers.Tokenizer.from_str` reads)."""
    return clip_tokenizer(tokenizer_dir, max_length).to_str()


# -- graphs --------------------------------------------------------------------------------------

def _export_clip_text(src, bundle: Path, index: dict, tmp: Path, say):
    """tokenizer/tokenizer.json built from vocab.json + merges.txt and checked against
    transformers' ids; returns the `tokenizers.Tokenizer`. (The text graph itself is exported with
    the others.)"""
    from tokenizers import Tokenizer

    (tmp / "text_encoder").mkdir()
    (tmp / "tokenizer").mkdir()
    tok_json = clip_tokenizer_json(src.path / index["components"]["tokenizer"])
    (tmp / "tokenizer" / "tokenizer.json").write_text(tok_json, encoding="utf-8")
    tok = Tokenizer.from_str(tok_json)
    ours = np.array([e.ids for e in tok.encode_batch(list(CHECK_PROMPTS))], np.int64)
    theirs = src.text.tokenizer(list(CHECK_PROMPTS), padding="max_length", max_length=MAX_LENGTH,
                                truncation=True, return_tensors="np").input_ids
    if ours.shape != theirs.shape or not np.array_equal(ours, theirs):
        bad = [p for p, a, b in zip(CHECK_PROMPTS, ours, theirs) if not np.array_equal(a, b)]
        raise OnnxCheckError(f"{bundle}: tokenizer.json gives other ids than transformers for {bad[:1]!r}")
    say(f"tokenizer: ids equal transformers' CLIPTokenizer on {len(CHECK_PROMPTS)} prompts")
    return tok


def _wrappers():
    """nn.Module wrappers giving each graph plain tensor inputs and outputs (torch imported here)."""
    import torch

    class TextGraph(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, input_ids):
            return self.model(input_ids).last_hidden_state

    class PairGraph(torch.nn.Module):
        def __init__(self, pair):
            super().__init__()
            self.pair = pair

        def forward(self, sample_albedo, sample_geometry, timestep, encoder_hidden_states, geometry_condition=None):
            extra = {} if geometry_condition is None else {"geometry_condition": geometry_condition}
            return self.pair(sample_albedo, sample_geometry, timestep, encoder_hidden_states, **extra)

    class DecoderGraph(torch.nn.Module):
        """latent -> image with the latent normalisation undone in the graph, as TorchBackend.decode."""

        def __init__(self, vae):
            super().__init__()
            self.vae = vae
            self.scale = float(vae.config.scaling_factor)
            self.shift = float(vae.config.get("shift_factor", None) or 0.0)

        def forward(self, latent):
            return self.vae.decode(latent / self.scale + self.shift).sample

    return TextGraph, PairGraph, DecoderGraph


def _dynamic(names: tuple[str, ...], axes: dict[int, str]) -> dict[str, dict[int, str]]:
    return {n: dict(axes) for n in names}


def _export(module, args: tuple, path: Path, inputs: tuple, outputs: tuple, dynamic_axes: dict, opset: int,
            external_threshold: int) -> str | None:
    """Trace `module` with the legacy exporter into `path`; weights inline, or in `path`.data when
    they exceed `external_threshold` bytes. Returns the side file's name or None."""
    import onnx
    import torch

    scratch = Path(tempfile.mkdtemp(prefix=".export.", dir=path.parent))
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # TracerWarnings for every Python-level shape check
            # Over 2 GiB the exporter itself writes one file per tensor beside the graph: hence the
            # scratch folder, re-saved below into one layout.
            torch.onnx.export(module.eval(), args, str(scratch / "model.onnx"), dynamo=False, opset_version=opset,
                              input_names=list(inputs), output_names=list(outputs), dynamic_axes=dynamic_axes,
                              do_constant_folding=True)
        model = onnx.load(str(scratch / "model.onnx"))
        weight_bytes = sum(len(t.raw_data) for t in model.graph.initializer)
        side = f"{path.name}.data" if weight_bytes > external_threshold else None
        if side:
            onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                            location=side, size_threshold=1024)
        else:
            onnx.save_model(model, str(path))
        return side
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _session(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _check(graph: str, path: Path, reference, cases: list[dict], dtype: str) -> GraphCheck:
    """Run the ONNX graph (CPU) and the float32 torch `reference` on each case (name -> float32 /
    int64 numpy input); the inputs are rounded to the graph's dtype first, for both."""
    import torch

    session = _session(path)
    err = ref_max = 0.0
    shapes = []
    for case in cases:
        feeds = {k: (v.astype(dtype) if v.dtype.kind == "f" else v) for k, v in case.items()}
        with torch.no_grad():
            want = reference(*[torch.from_numpy(v.astype(np.float32) if v.dtype.kind == "f" else v)
                               for v in feeds.values()])
        want = want if isinstance(want, (tuple, list)) else (want,)
        got = session.run(None, feeds)
        for w, g in zip(want, got, strict=True):
            w = w.float().numpy()
            if w.shape != g.shape:
                raise OnnxCheckError(f"{path}: output shape {g.shape}, torch gives {w.shape}")
            err = max(err, float(np.abs(g.astype(np.float32) - w).max()))
            ref_max = max(ref_max, float(np.abs(w).max()))
        shapes.append(" ".join("x".join(map(str, v.shape)) for v in case.values()))
    return GraphCheck(graph, shapes, err, ref_max, TOLERANCE[dtype])


def export_onnx(bundle: str | os.PathLike, out: str | os.PathLike, *, fp16: bool = False, opset: int = OPSET,
                progress: Progress | None = None, external_data_threshold: int = EXTERNAL_DATA_THRESHOLD,
                seed: int = 0) -> OnnxExport:
    """Export the torch bundle at `bundle` to an ONNX bundle at `out` (written to a temporary folder
    beside it and renamed into place when complete and checked).

    fp16: the pair and the albedo decoder in float16 (for GPUs); the geometry decoder (positions)
        and the text encoder stay float32 (the
        legacy exporter gives CLIP's fp16 LayerNormalization mixed input types, which onnxruntime
        rejects; it runs twice per generation, so its precision costs nothing).
    progress: called with one line per step (export, check errors).
    seed: of the random check inputs.
    Raises OnnxCheckError when a graph's error exceeds TOLERANCE (nothing is written then).
    """
    import copy

    import torch

    from gimdiff_cli import __version__
    from gimdiff_cli.bundle_index import FORMAT, FORMAT_VERSION, INDEX, bundle_settings, read_index
    from gimdiff_cli.model_card import INDEX_KEY as MODEL_CARD_KEY
    from gimdiff_cli.model_card import copy_card
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.text.encoders import SentenceText

    say = progress or (lambda line: None)
    bundle, out = Path(bundle), Path(out)
    index = read_index(bundle)
    if index.get("backend", "torch") != "torch":
        raise InputError(f"{bundle / INDEX}: a {index.get('backend')} bundle; export needs a torch bundle")
    if opset < 14:
        raise InputError(f"--opset {opset}: want 14 or newer (scaled_dot_product_attention needs 14)")
    if out.resolve() == bundle.resolve():
        raise InputError(f"{out}: is the torch bundle itself; write the ONNX bundle elsewhere")
    if out.exists() and not (out.is_dir() and ((out / INDEX).is_file() or not any(out.iterdir()))):
        raise InputError(f"{out}: exists and is not a gimdiff bundle (or an empty folder); not replacing it")
    dtype = "float16" if fp16 else "float32"
    src = load_bundle(bundle, device="cpu", dtype=torch.float32)
    latents = index["latents"]
    ca, cg = int(latents["albedo_channels"]), int(latents["geometry_channels"])
    factor = int(latents["vae_scale_factor"])
    multiple = 2 ** int(src.pair.base.num_upsamplers)
    latent = max(multiple, int(index.get("defaults", {}).get("resolution", 64 * factor)) // factor // multiple * multiple)
    small = max(multiple, latent // 2 // multiple * multiple)
    width = int(src.text.width)
    sentence = isinstance(src.text, SentenceText)  # already ONNX: copied, not exported
    tokens = int(src.text.tokens) if sentence else MAX_LENGTH
    rng = np.random.default_rng(seed)
    TextGraph, PairGraph, DecoderGraph = _wrappers()

    def half(module):
        return copy.deepcopy(module).half() if fp16 else module

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would otherwise become the bundle's mode
    try:
        for name in ("pair", "albedo_vae", "geometry_vae", "scheduler"):
            (tmp / name).mkdir()
        graphs, checks = {}, []
        if sentence:
            shutil.copytree(src.text.folder, tmp / "text_encoder")
            say(f"text encoder: {src.text.folder} copied (an ONNX sentence encoder already)")
        else:
            tok = _export_clip_text(src, bundle, index, tmp, say)

        def run(graph, module, reference, args, file, inputs, outputs, axes, cases, graph_dtype, extra=None):
            path = tmp / file
            say(f"{graph}: exporting to {file} ({graph_dtype}, opset {opset})")
            side = _export(module, args, path, inputs, outputs, axes, opset, external_data_threshold)
            check = _check(graph, path, reference, cases, graph_dtype)
            checks.append(check)
            say(f"{graph}: max abs error {check.max_abs_error:.2e} vs torch (max |output| "
                f"{check.max_abs_reference:.3g}; shapes {'; '.join(check.shapes)})")
            if not check.passed:
                raise OnnxCheckError(f"{graph}: max abs error {check.max_abs_error:.3g} vs torch exceeds "
                                     f"{check.tolerance:g} x max(1, {check.max_abs_reference:.3g})")
            graphs[graph] = {"file": file, "dtype": graph_dtype, "inputs": list(inputs), "outputs": list(outputs),
                             "external_data": side, "max_abs_error": check.max_abs_error, **(extra or {})}

        if not sentence:  # CLIP text encoder, float32 always
            text = TextGraph(src.text.model)
            ids = np.array([e.ids for e in tok.encode_batch(["", "a red mushroom"])], np.int64)
            vocab_size = int(src.text.model.config.vocab_size)
            run("text_encoder", text, text, (torch.from_numpy(ids),), "text_encoder/model.onnx", TEXT_INPUTS,
                TEXT_OUTPUTS, _dynamic(TEXT_INPUTS + TEXT_OUTPUTS, {0: "batch"}),
                [{"input_ids": ids}, {"input_ids": rng.integers(0, vocab_size, (3, MAX_LENGTH), dtype=np.int64)}],
                "float32")

        # the pair, as one graph
        self_conditioned = bool(src.pair.geometry_self_condition)
        pair_inputs = PAIR_INPUTS + ((SELF_CONDITION_INPUT,) if self_conditioned else ())

        def pair_case(b, size):
            case = {"sample_albedo": rng.standard_normal((b, ca, size, size), dtype=np.float32),
                    "sample_geometry": rng.standard_normal((b, cg, size, size), dtype=np.float32),
                    "timestep": rng.integers(0, 1000, (b,), dtype=np.int64),
                    "encoder_hidden_states": rng.standard_normal((b, tokens, width), dtype=np.float32)}
            if self_conditioned:
                case[SELF_CONDITION_INPUT] = rng.standard_normal((b, cg, size, size), dtype=np.float32)
            return case

        tdt = torch.float16 if fp16 else torch.float32
        trace = {k: torch.from_numpy(v).to(tdt) if v.dtype.kind == "f" else torch.from_numpy(v)
                 for k, v in pair_case(2, latent).items()}
        spatial = {0: "batch", 2: "height", 3: "width"}
        axes = {**_dynamic(PAIR_INPUTS[:2] + PAIR_OUTPUTS + pair_inputs[4:], spatial), "timestep": {0: "batch"},
                "encoder_hidden_states": {0: "batch"}}
        run("pair", PairGraph(half(src.pair)), PairGraph(src.pair), tuple(trace.values()), "pair/model.onnx",
            pair_inputs, PAIR_OUTPUTS, axes, [pair_case(2, latent), pair_case(3, small)], dtype)

        # the two decoders, latent normalisation included
        # The geometry decoder stays float32 under --fp16: float16 rounds model-space positions by
        # about 5e-4, a fifth of the pixel spacing at 768 px; the albedo decoder's 8-bit output does not care.
        for graph, vae, channels in (("albedo_vae", src.albedo_vae, ca), ("geometry_vae", src.geometry_vae, cg)):
            ref = DecoderGraph(vae)
            gdt, gtype = (tdt, dtype) if graph == "albedo_vae" else (torch.float32, "float32")
            z = torch.from_numpy(rng.standard_normal((2, channels, latent, latent), dtype=np.float32)).to(gdt)
            cases = [{"latent": rng.standard_normal((b, channels, s, s), dtype=np.float32)}
                     for b, s in ((2, latent), (1, small))]
            run(graph, DecoderGraph(half(vae) if graph == "albedo_vae" else vae), ref, (z,), f"{graph}/decoder.onnx",
                DECODER_INPUTS, DECODER_OUTPUTS, _dynamic(DECODER_INPUTS + DECODER_OUTPUTS, spatial), cases, gtype,
                {"scaling_factor": ref.scale, "shift_factor": ref.shift, "scaling_in_graph": True,
                 "out_channels": int(vae.config.out_channels)})

        (tmp / "scheduler" / "scheduler_config.json").write_text(
            json.dumps(src.scheduler_config, indent=2, sort_keys=True), encoding="utf-8")
        settings = bundle_settings(index)
        new_index = {"format": FORMAT, "format_version": FORMAT_VERSION, "backend": "onnx",
                     "created_by": f"gimdiff {__version__}",
                     "components": {**{c: c for c in ("pair", "albedo_vae", "geometry_vae", "text_encoder",
                                                     "scheduler")}, "tokenizer": "text_encoder" if sentence else "tokenizer"},
                     **settings,
                     "onnx": {"opset": opset, "dtype": dtype, "exporter": f"torch.onnx legacy (torch {torch.__version__})",
                              "exported_from": str(bundle), "max_length": tokens, "text_width": width,
                              "latent_multiple": multiple,
                              "tokenizer": "text_encoder/tokenizer.json" if sentence else "tokenizer/tokenizer.json",
                              "graphs": graphs}}
        card = copy_card(bundle, tmp)  # the card describes the model, whatever runs it
        if card is not None:
            new_index[MODEL_CARD_KEY] = card
        (tmp / INDEX).write_text(json.dumps(new_index, indent=2, sort_keys=True), encoding="utf-8")
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return OnnxExport(path=out, dtype=dtype, opset=opset, checks=checks)


def store_initializers_fp16(path: str | os.PathLike, min_elements: int = 16) -> int:
    """Rewrite a float32 graph so that its large weights are stored as float16 and cast back to
    float32 when the session is created (onnxruntime folds the Casts): the file halves, the
    arithmetic stays float32. Exact when the weights are already float16 values (the default
    model's are, so torch and ONNX compute with identical numbers). Returns the bytes saved."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    path = Path(path)
    model = onnx.load(str(path))
    graph = model.graph
    keep, casts, saved = [], [], 0
    for init in graph.initializer:
        if init.data_type != TensorProto.FLOAT or int(np.prod(init.dims)) < min_elements:
            keep.append(init)
            continue
        values = numpy_helper.to_array(init)
        half = values.astype(np.float16)
        keep.append(numpy_helper.from_array(half, f"{init.name}__fp16"))
        casts.append(helper.make_node("Cast", [f"{init.name}__fp16"], [init.name], to=TensorProto.FLOAT,
                                      name=f"{init.name}__cast"))
        saved += values.nbytes - half.nbytes
    del graph.initializer[:]
    graph.initializer.extend(keep)
    nodes = casts + list(graph.node)  # the casts first: the graph stays topologically sorted
    del graph.node[:]
    graph.node.extend(nodes)
    onnx.checker.check_model(model)
    atomic_write_bytes(path, model.SerializeToString())
    return saved
