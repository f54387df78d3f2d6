"""Native calls in a child process (convert/isolate.py) and the xatlas unwrap that survives
xatlas's crashes (convert/unwrap.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import trimesh

from gimdiff_cli.convert import unwrap
from gimdiff_cli.convert.isolate import ChildCrashed, ChildFailed, call_in_child, isolation_available
from gimdiff_cli.convert.pipeline import convert_mesh
from gimdiff_cli.errors import InputError

needs_fork = pytest.mark.skipif(not isolation_available(), reason="calls run in a child on Linux only")


def _arrays(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.arange(n, dtype=np.uint32).reshape(-1, 3), np.linspace(0, 1, 2 * n, dtype=np.float32).reshape(-1, 2)


def _crash() -> tuple:
    os.kill(os.getpid(), signal.SIGSEGV)
    time.sleep(10)
    return ()


def _raise() -> tuple:
    raise ValueError("bad faces")


def test_child_answers_with_the_arrays_of_the_call():
    want = _arrays(3 * 100_000)  # a few MB: more than a pipe holds at once
    got = call_in_child(_arrays, 3 * 100_000)
    assert len(got) == 2
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.shape == w.shape
        np.testing.assert_array_equal(g, w)


@needs_fork
def test_a_crash_in_the_child_is_an_exception_here():
    with pytest.raises(ChildCrashed, match="signal SIGSEGV"):
        call_in_child(_crash)
    with pytest.raises(ChildFailed, match="ValueError: bad faces"):
        call_in_child(_raise)
    assert call_in_child(_arrays, 3)[0].shape == (1, 3)  # and the next call works


@needs_fork
def test_ctrl_c_stops_a_long_call_and_its_child(tmp_path):
    pid_file = tmp_path / "child.pid"
    script = textwrap.dedent(f"""
        import os, time
        from gimdiff_cli.convert.isolate import call_in_child
        def hang():
            open({str(pid_file)!r}, "w").write(str(os.getpid()))
            signal_proof = time.time() + 60
            while time.time() < signal_proof:  # busy, as a native loop would be
                pass
            return ()
        try:
            call_in_child(hang)
        except KeyboardInterrupt:
            try:  # asked before this process exits (the kernel kills an orphaned child anyway)
                os.kill(int(open({str(pid_file)!r}).read()), 0)
                print("interrupted, child still there", flush=True)
            except ProcessLookupError:
                print("interrupted, child gone", flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    deadline = time.time() + 30
    while not pid_file.exists() or not pid_file.read_text():
        assert time.time() < deadline, "the child never started"
        time.sleep(0.05)
    start = time.time()
    proc.send_signal(signal.SIGINT)  # to the parent alone: it must stop the child itself
    out, _ = proc.communicate(timeout=20)
    assert out.strip() == "interrupted, child gone" and time.time() - start < 10


def _sphere(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return m.vertices.astype(np.float32), m.faces.astype(np.uint32)


@needs_fork
def test_unwrap_cuts_the_faces_in_pieces_when_xatlas_crashes(monkeypatch, tmp_path):
    parametrize = unwrap._parametrize
    log = tmp_path / "calls"

    def crashes_on_closed_surfaces(vertices, faces):  # a closed sphere crashes it, open pieces do not
        with open(log, "a") as f:  # (each call runs in its own child)
            f.write(f"{len(faces)}\n")
        if len(faces) > 700:
            _crash()
        return parametrize(vertices, faces)

    monkeypatch.setattr(unwrap, "_parametrize", crashes_on_closed_surfaces)
    vertices, faces = _sphere(3)  # 1280 faces
    uv = unwrap.face_uvs(vertices, faces)
    assert uv.shape == (len(faces), 3, 2) and np.isfinite(uv).all()
    # Every face got a non-degenerate UV triangle, from one of the two halves.
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    assert (np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0).all()
    # The whole sphere (crashed), then its two halves.
    assert log.read_text().split() == ["1280", "640", "640"]


@needs_fork
def test_unwrap_gives_up_with_a_message_when_every_piece_crashes(monkeypatch, tmp_path):
    monkeypatch.setattr(unwrap, "_parametrize", lambda vertices, faces: _crash())
    vertices, faces = _sphere(1)
    with pytest.raises(unwrap.UnwrapFailed, match=r"crashed \(signal SIGSEGV\) unwrapping 80 faces without UVs, also when cut into 16 pieces$"):
        unwrap.face_uvs(vertices, faces)
    path = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=1).export(path)
    with pytest.raises(InputError, match=rf"^{path}: xatlas crashed \(signal SIGSEGV\)"):
        convert_mesh(path, resolution=64)


def test_a_sphere_that_crashes_xatlas_converts(tmp_path):
    """xatlas 0.0.11 segfaults on this exact icosphere of 81,920 faces (no UVs); converted in
    pieces it covers the whole surface."""
    path = tmp_path / "ico6.ply"
    trimesh.creation.icosphere(subdivisions=6).export(path)
    result = convert_mesh(path, resolution=128)
    assert result.report["area_covered"] > 0.99
    assert result.report["charts_xatlas"] >= 2


@needs_fork
def test_a_batch_worker_survives_xatlas_crashing_too(monkeypatch, tmp_path):
    """Batch workers are forked processes themselves: their xatlas calls run in children of
    theirs, and a crash there is cut into pieces as in one-mesh runs."""
    from gimdiff_cli.convert.batch import run_batch

    parametrize = unwrap._parametrize

    def crashes_on_closed_surfaces(vertices, faces):
        if len(faces) > 700:
            _crash()
        return parametrize(vertices, faces)

    monkeypatch.setattr(unwrap, "_parametrize", crashes_on_closed_surfaces)  # forked workers inherit it
    (tmp_path / "in").mkdir()
    trimesh.creation.icosphere(subdivisions=3).export(tmp_path / "in" / "ball.ply")
    summary = run_batch(tmp_path / "in", tmp_path / "out", resolution=64, workers=1)
    assert summary.ok == 1 and summary.errors == 0, summary.rows
    assert summary.rows[0]["charts"] >= 2 and summary.rows[0]["area_covered"] > 0.99


def test_a_long_unwrap_is_announced_in_one_line(monkeypatch, tmp_path):
    from click.testing import CliRunner

    from gimdiff_cli.cli import main
    from gimdiff_cli.convert import pipeline

    path = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=2).export(path)  # 320 faces, none with UVs
    monkeypatch.setattr(pipeline, "SLOW_UNWRAP_FACES", 319)
    said = CliRunner().invoke(main, ["convert", str(path), "-o", str(tmp_path / "a.npz"), "--resolution", "64"])
    assert said.exit_code == 0, said.output
    assert f"gimdiff: {path}: unwrapping 320 faces without UVs with xatlas (this can take minutes)" in said.stderr
    monkeypatch.setattr(pipeline, "SLOW_UNWRAP_FACES", 320)
    quiet = CliRunner().invoke(main, ["convert", str(path), "-o", str(tmp_path / "b.npz"), "--resolution", "64"])
    assert quiet.exit_code == 0 and "unwrapping" not in quiet.stderr
