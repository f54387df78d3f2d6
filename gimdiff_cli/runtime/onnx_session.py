"""onnxruntime sessions as gimdiff opens them: which execution providers, and the CPU session
options measured on the 2-core development machine (docs/onnx.md): all graph optimisations,
sequential execution, intra-op threads = one per physical core ($GIMDIFF_ORT_THREADS), inter-op
threads 1, no spin-waiting between runs ($GIMDIFF_ORT_SPINNING=1 turns it on). Shared by the ONNX
backend and the sentence encoder (gimdiff_cli/text/sentence.py), which both backends run.

`open_session` caches what the optimisation makes of a CPU graph (docs/onnx.md, "Optimised-graph
cache"): onnxruntime spends most of a small bundle's opening time optimising (0.4 s of the
default model's 0.6 s), and the optimised graph, loaded with optimisation off, computes the same
bits. The result depends on the instruction set (layout transforms pick block sizes per CPU), so
the key holds the CPU's identity with the graph's bytes and onnxruntime's version.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import threading
from pathlib import Path

from gimdiff_cli.errors import InputError

CUDA, CPU = "CUDAExecutionProvider", "CPUExecutionProvider"


def pick_providers(device: str, available: list[str]) -> list[str]:
    """onnxruntime providers for `device` (auto, cpu, cuda), most preferred first."""
    if device == "auto":
        return [CUDA, CPU] if CUDA in available else [CPU]
    if device == "cpu":
        return [CPU]
    if device == "cuda":
        if CUDA not in available:
            raise InputError(f"--device cuda: this onnxruntime has no CUDA provider (it has {', '.join(available)}; "
                             "install onnxruntime-gpu)")
        return [CUDA, CPU]
    raise InputError(f"--device {device}: the ONNX backend runs on cpu or cuda")


def session_options(threads: int | None = None, spinning: bool | None = None):
    """SessionOptions with this project's measured CPU defaults (module docstring, docs/onnx.md).
    threads: intra-op threads (default: $GIMDIFF_ORT_THREADS, else 0 = one per physical core).
    spinning: let idle intra-op threads spin-wait for work, onnxruntime's own default (default:
        $GIMDIFF_ORT_SPINNING=1 turns it on, else off)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if threads is None:
        env = os.environ.get("GIMDIFF_ORT_THREADS", "")
        if env and not env.isdigit():
            raise InputError(f"GIMDIFF_ORT_THREADS={env!r}: want a number of threads (0 = all cores)")
        threads = int(env) if env else 0
    if spinning is None:
        env = os.environ.get("GIMDIFF_ORT_SPINNING", "0")
        if env not in ("0", "1"):
            raise InputError(f"GIMDIFF_ORT_SPINNING={env!r}: want 0 or 1")
        spinning = env == "1"
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    # Spinning makes a step ~20 % faster on an idle machine and ~2x slower on a busy one (other
    # processes, parallel workers, the tests): off by default.
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    options.log_severity_level = 3  # warnings about unused initialisers etc. are for exporters, not users
    return options


def cache_folder() -> Path | None:
    """Where optimised graphs are kept: $GIMDIFF_CACHE_DIR, else $XDG_CACHE_HOME/gimdiff, else
    ~/.cache/gimdiff; the graphs go in its onnxruntime/ folder. None when $GIMDIFF_ORT_CACHE=0."""
    env = os.environ.get("GIMDIFF_ORT_CACHE", "1")
    if env not in ("0", "1"):
        raise InputError(f"GIMDIFF_ORT_CACHE={env!r}: want 0 (off) or 1 (on)")
    if env == "0":
        return None
    root = os.environ.get("GIMDIFF_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "gimdiff")
    return Path(root) / "onnxruntime"


@functools.cache  # read once a process: a generation opens four graphs
def _cpu_identity() -> str:
    """The CPU's model and instruction-set flags (Linux), else what platform knows of it."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
        wanted = [ln for ln in lines if ln.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
        if wanted:
            return "\n".join(dict.fromkeys(wanted))  # one line per distinct value (every core repeats them)
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def cache_key(model_bytes: bytes, ort_version: str) -> str:
    """Name of the optimised form of a graph: its bytes, onnxruntime's version, the CPU, the level."""
    h = hashlib.sha256(model_bytes)
    for part in (ort_version, _cpu_identity(), "ORT_ENABLE_ALL"):
        h.update(b"\0" + part.encode())
    return h.hexdigest()[:40]


def open_session(model: str | os.PathLike, providers: list[str], threads: int | None = None,
                 external_data: bool = False):
    """An onnxruntime InferenceSession of `model` with session_options(threads).

    On the CPU provider alone, the graph optimised once (ORT_ENABLE_ALL) is kept in cache_folder()
    and later opened with optimisation off: same outputs bit for bit, about 0.35 s sooner for the
    default model's pair. Not for graphs with external data (a multi-GB copy, hashing GBs per
    open) nor CUDA (its fused nodes are the provider's). A cache that cannot be read or written is
    bypassed: it only ever costs the optimisation it would have saved. Raises what onnxruntime
    raises for a graph it cannot load."""
    import onnxruntime as ort

    model = Path(model)
    folder = cache_folder()
    if folder is None or external_data or list(providers) != [CPU]:
        return ort.InferenceSession(str(model), session_options(threads), providers=providers)
    data = model.read_bytes()
    cached = folder / f"{cache_key(data, ort.__version__)}.onnx"
    if cached.is_file():
        options = session_options(threads)
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        try:
            return ort.InferenceSession(str(cached), options, providers=providers)
        except Exception:  # a truncated or foreign file under the cache's name: made again below
            pass
    partial = cached.with_name(f".{cached.stem}.{os.getpid()}.{threading.get_ident()}.onnx")  # one per writer
    try:
        folder.mkdir(parents=True, exist_ok=True)
        options = session_options(threads)
        options.optimized_model_filepath = str(partial)
        session = ort.InferenceSession(data, options, providers=providers)
        os.replace(partial, cached)  # whole files only under the cache's names (replacing a bad one)
        return session
    except Exception:  # an unwritable cache, or a graph onnxruntime refuses: the latter raises below
        try:
            partial.unlink(missing_ok=True)
        except OSError:
            pass
    return ort.InferenceSession(data, session_options(threads), providers=providers)
