"""The optimised-graph cache of runtime/onnx_session.py: what it saves opens with optimisation off
and computes the same bits; a bad or unwritable cache never stops a session from opening."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from gimdiff_cli.errors import InputError
from gimdiff_cli.runtime.onnx_session import CPU, cache_folder, cache_key, open_session, session_options

# A real graph of the package (the default model's albedo decoder: convolutions, group norms,
# attention; 1.7 MB), so the optimisations that matter (fusions, layout transforms) take part.
DECODER = Path(__file__).resolve().parents[1] / "gimdiff_cli/assets/default_model/onnx/albedo_vae/decoder.onnx"


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("GIMDIFF_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("GIMDIFF_ORT_CACHE", raising=False)
    return tmp_path / "cache" / "onnxruntime"


def _latents(session, batch: int) -> dict[str, np.ndarray]:
    (inp,) = session.get_inputs()
    shape = [batch, *[16 if not isinstance(d, int) else d for d in inp.shape[1:]]]
    return {inp.name: np.random.default_rng(0).standard_normal(shape).astype(np.float32)}


def _plain(model: Path):
    return ort.InferenceSession(str(model), session_options(), providers=[CPU])


def test_second_open_loads_the_optimised_graph_and_computes_the_same_bits(cache):
    first = open_session(DECODER, [CPU])
    saved = list(cache.glob("*.onnx"))
    assert len(saved) == 1 and not list(cache.glob(".*")), "one whole file, no partial one left"
    second = open_session(DECODER, [CPU])
    assert Path(second._model_path) == saved[0]  # opened from the cache, not from the bundle
    plain = _plain(DECODER)
    for batch in (1, 2):
        feed = _latents(plain, batch)
        (want,) = plain.run(None, feed)
        for session in (first, second):
            (got,) = session.run(None, feed)
            assert np.array_equal(got, want)


def test_a_corrupt_cache_file_is_replaced(cache):
    open_session(DECODER, [CPU])
    (saved,) = cache.glob("*.onnx")
    saved.write_bytes(b"not an onnx graph")
    session = open_session(DECODER, [CPU])
    feed = _latents(session, 1)
    assert np.array_equal(session.run(None, feed)[0], _plain(DECODER).run(None, feed)[0])
    assert saved.stat().st_size > 1000  # made again
    assert Path(open_session(DECODER, [CPU])._model_path) == saved


def test_an_unwritable_cache_is_bypassed(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("the cache folder cannot be made under a file")
    monkeypatch.setenv("GIMDIFF_CACHE_DIR", str(blocker))
    session = open_session(DECODER, [CPU])
    feed = _latents(session, 1)
    assert np.array_equal(session.run(None, feed)[0], _plain(DECODER).run(None, feed)[0])


def test_switched_off_and_bad_settings(cache, monkeypatch):
    monkeypatch.setenv("GIMDIFF_ORT_CACHE", "0")
    assert cache_folder() is None
    open_session(DECODER, [CPU])
    assert not cache.exists()
    monkeypatch.setenv("GIMDIFF_ORT_CACHE", "yes")
    with pytest.raises(InputError, match="GIMDIFF_ORT_CACHE"):
        open_session(DECODER, [CPU])


def test_external_data_graphs_are_not_cached(cache):
    open_session(DECODER, [CPU], external_data=True)
    assert not cache.exists()


def test_the_key_follows_the_graph_and_the_runtime():
    data = DECODER.read_bytes()
    key = cache_key(data, ort.__version__)
    assert key == cache_key(data, ort.__version__)
    assert key != cache_key(data[:-1] + bytes([data[-1] ^ 1]), ort.__version__)
    assert key != cache_key(data, ort.__version__ + ".post1")


def test_a_graph_onnxruntime_refuses_still_raises(cache, tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage")
    with pytest.raises(Exception):
        open_session(bad, [CPU])
    assert not list(cache.glob("*.onnx")) and not list(cache.glob(".*"))


def test_a_bad_setting_is_one_line_from_the_cli(tmp_path):
    env = dict(os.environ, GIMDIFF_ORT_CACHE="maybe")
    out = subprocess.run([sys.executable, "-m", "gimdiff_cli", "generate", "a blue mug", "-o", str(tmp_path / "m.glb")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode != 0 and not (tmp_path / "m.glb").exists()
    assert out.stderr.strip().splitlines()[-1].startswith("gimdiff: error: GIMDIFF_ORT_CACHE='maybe'"), out.stderr
    assert "Traceback" not in out.stderr
