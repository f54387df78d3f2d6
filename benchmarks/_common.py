"""Helpers shared by the benchmark scripts: one-core setup, timing, the machine, tables."""

from __future__ import annotations

import os

# One core, as the targets are stated: set before numpy loads its thread pools.
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import platform  # noqa: E402
import time  # noqa: E402


def best_of(fn, repeats: int = 5) -> float:
    """The fastest of `repeats` calls, in seconds (the least disturbed by the rest of the machine)."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} logical cores, Python {platform.python_version()}"


def table(header: list[str], rows: list[list]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def guidance_interval_arg(text: str):
    """argparse type of a --guidance-interval LOW,HIGH option (gimdiff generate's)."""
    import argparse

    from gimdiff_cli.errors import InputError
    from gimdiff_cli.generate import parse_guidance_interval

    try:
        return parse_guidance_interval(text)
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
