"""onnxruntime sessions as gimdiff opens them: which execution providers, and the CPU session
options measured on the 2-core development machine (docs/onnx.md): all graph optimisations,
sequential execution, intra-op threads = one per physical core ($GIMDIFF_ORT_THREADS), inter-op
threads 1, no spin-waiting between runs ($GIMDIFF_ORT_SPINNING=1 turns it on). Shared by the ONNX
backend and the sentence encoder (gimdiff_cli/text/sentence.py), which both backends run.
"""

from __future__ import annotations

import os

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
