"""benchmarks/gpu.py, the GPU check, in its dry mode: every code path at tiny sizes on the CPU, so
that the script is known to work before it first meets a GPU (issue 16)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO

pytest.importorskip("torch")
pytest.importorskip("diffusers")


def test_the_gpu_check_runs_end_to_end_in_its_dry_mode(tmp_path):
    out = tmp_path / "gpu.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu.py"), "--dry", "--out", str(out)],
                       capture_output=True, text=True, timeout=900, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["dry"] and report["generate"]["geometry_dtype"] == "float32"
    assert report["generate"]["generate_s"] > 0 and len(report["train"]) == 2
    assert all(t["samples_per_s"] > 0 for t in report["train"])
    assert report["cuda_tests"]["returncode"] == 0 and "skipped" in report["cuda_tests"]["summary"]
    assert "1. generate" in r.stdout and "2. pair-stage training step" in r.stdout
