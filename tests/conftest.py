"""Shared fixtures: small analytic GIMs and the Khronos glTF validator (through node)."""

from __future__ import annotations

import os

# Tiny models run fastest on one thread, and OpenMP's spinning threads slow everything down badly
# when the machine is oversubscribed (parallel pytest, CLI subprocesses). Set before torch loads;
# subprocesses inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import importlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gimdiff_cli.gim import GeometryImage

REPO = Path(__file__).resolve().parents[1]
VALIDATOR = REPO / "tests" / "validator"
SHARED_MESHES = REPO.parent / "shared" / "meshes"
BENCHMARKS = REPO / "benchmarks"


def grid_gim(h: int, w: int, chart_cols: int = 1, gap: int = 0, seed: int = 0) -> GeometryImage:
    """A GIM whose charts are vertical bands of a wavy sheet: `chart_cols` bands of equal width
    separated by `gap` invalid columns. Positions are a smooth height field (unique per pixel);
    albedo is random."""
    rng = np.random.default_rng(seed)
    i, j = np.mgrid[0:h, 0:w].astype(np.float64)
    x, z = j / max(w - 1, 1) - 0.5, 0.5 - i / max(h - 1, 1)
    xyz = np.stack([x, 0.05 * np.sin(7 * x) * np.cos(5 * z), z], -1).astype(np.float32)
    chart = np.full((h, w), -1, np.int32)
    band = (w - gap * (chart_cols - 1)) // chart_cols
    for k in range(chart_cols):
        start = k * (band + gap)
        chart[:, start:start + band] = k
    mask = chart >= 0
    xyz[~mask] = 0
    albedo = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return GeometryImage(xyz=xyz, mask=mask, albedo=albedo, chart=chart, meta={"source": "grid_gim"})


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Optimised onnxruntime graphs (runtime/onnx_session.py) go to a folder of this run, not the
    user's ~/.cache; subprocesses (the CLI tests) inherit it."""
    os.environ["GIMDIFF_CACHE_DIR"] = str(tmp_path_factory.mktemp("gimdiff-cache"))


@pytest.fixture(scope="module")
def benchmarks():
    """`benchmarks(name)` imports a benchmark script as the scripts import each other (benchmarks/
    on sys.path); everything that changed is undone after the module's tests: benchmarks/ holds an
    onnx.py that would shadow the onnx package for every later test, and _common.py sets thread
    variables."""
    try:
        import onnx  # noqa: F401  (the package first: an import while benchmarks/ leads sys.path gets onnx.py)
    except ImportError:
        pass
    saved_env, saved_path = dict(os.environ), list(sys.path)
    sys.path.insert(0, str(BENCHMARKS))
    try:
        yield importlib.import_module
    finally:
        sys.path[:] = saved_path
        os.environ.clear()
        os.environ.update(saved_env)
        for name, module in list(sys.modules.items()):
            if Path(getattr(module, "__file__", None) or "/").resolve().parent == BENCHMARKS:
                del sys.modules[name]


@pytest.fixture(scope="session")
def gltf_validate():
    """A function that validates GLB files with the Khronos validator and returns its reports.

    Skips where node is missing; where node is present the validator must be installed (the
    README's test command does it), so that a missing install fails loudly instead of skipping.
    """
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the glTF validator cannot run")
    if not (VALIDATOR / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("gltf-validator is missing: run `npm install --prefix tests/validator`")

    def validate(*paths: Path) -> list[dict]:
        out = subprocess.run([node, str(VALIDATOR / "validate.js"), *map(str, paths)],
                             capture_output=True, text=True, timeout=300, check=True)
        return [json.loads(line) for line in out.stdout.splitlines()]

    return validate


def whole_and_resumed(cfg, run_a: Path, run_b: Path, step: int) -> tuple[dict, dict]:
    """Train `cfg` into run_a in one go and into run_b stopped after global step `step` and resumed
    (`--resume`) -> the weights of each run's last checkpoint (name -> tensor)."""
    from gimdiff_cli.train.checkpoint import latest_checkpoint, load_checkpoint
    from gimdiff_cli.train.loop import train

    class Stop(Exception):
        pass

    def stop(event):
        if event["type"] == "step" and event["step"] == step:
            raise Stop

    train(cfg, run_a)
    with pytest.raises(Stop):
        train(cfg, run_b, callback=stop)
    train(cfg, run_b, resume=True)
    return tuple(load_checkpoint(latest_checkpoint(r))[0] for r in (run_a, run_b))
