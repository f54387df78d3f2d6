import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import trimesh

from conftest import REPO
from convert_meshes import cube_six_islands, quad, save
from gimdiff_cli.convert.batch import find_meshes, load_captions, read_manifest, run_batch, shard_of
from gimdiff_cli.gim import load_gim


def make_folder(root):
    save(cube_six_islands(), root / "a" / "cube.glb")
    save(quad(), root / "b" / "cube.glb")  # same name, other folder: must not collide
    save(trimesh.creation.icosphere(subdivisions=1), root / "ball.ply")
    (root / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    (root / "notes.txt").write_text("not a mesh")
    return root


def cli(*args):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "gimdiff_cli", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=300)


def test_batch_converts_records_failures_and_resumes(tmp_path):
    src = make_folder(tmp_path / "in")
    out = tmp_path / "out"
    (tmp_path / "caps.csv").write_text("id,caption\na/cube,a red cube\na/cube,a box\nball,a ball\n")
    done = cli("convert", src, "-o", out, "--resolution", "64", "--workers", "2", "--captions", tmp_path / "caps.csv",
               "--timeout", "120")
    assert done.returncode == 1, done.stderr  # one input failed
    assert "Traceback" not in done.stderr
    rows = {r["source"]: r for r in map(json.loads, (out / "manifest.jsonl").read_text().splitlines())}
    assert set(rows) == {"a/cube.glb", "b/cube.glb", "ball.ply", "broken.obj"}
    assert rows["broken.obj"]["status"] == "error" and "broken.obj" in rows["broken.obj"]["reason"]
    for name in ("a/cube.glb", "b/cube.glb", "ball.ply"):
        assert rows[name]["status"] == "ok", rows[name]
        assert load_gim(rows[name]["output"]).valid_pixels > 0
    assert rows["a/cube.glb"]["charts"] == 6 and rows["a/cube.glb"]["captions"] == ["a red cube", "a box"]
    assert rows["ball.ply"]["captions"] == ["a ball"] and rows["ball.ply"]["hand_uv_fraction"] == 0.0
    assert (out / "a" / "cube.npz").is_file() and (out / "b" / "cube.npz").is_file()
    assert sorted(done.stdout.splitlines())[-1].endswith("manifest.jsonl")
    # A rerun skips what is done and only retries the failure.
    again = cli("convert", src, "-o", out, "--resolution", "64")
    assert again.returncode == 1 and "3 already done" in again.stderr
    assert len((out / "manifest.jsonl").read_text().splitlines()) == 5
    assert read_manifest(out)["broken.obj"]["status"] == "error"


def test_min_manual_uv_skips_without_failing(tmp_path):
    src = tmp_path / "in"
    save(trimesh.creation.icosphere(subdivisions=1), src / "ball.ply")
    summary = run_batch(src, tmp_path / "out", resolution=32, min_manual_uv=0.8)
    assert (summary.ok, summary.skipped, summary.errors, summary.exit_code) == (0, 1, 0, 0)
    assert "below --min-manual-uv" in summary.rows[0]["reason"]


def test_shards_partition_the_folder(tmp_path):
    root = tmp_path / "in"
    for k in range(40):
        (root / f"d{k % 3}").mkdir(parents=True, exist_ok=True)
        (root / f"d{k % 3}" / f"m{k}.obj").write_text("")
    everything = find_meshes(root)
    assert len(everything) == 40
    shards = [find_meshes(root, (i, 4)) for i in range(4)]
    assert sorted(p for s in shards for p in s) == everything
    assert all(len(s) > 0 for s in shards)
    assert shard_of("d0/m0.obj", 4) == shard_of("d0/m0.obj", 4)


def test_captions_from_jsonl_and_bad_captions(tmp_path):
    p = tmp_path / "c.jsonl"
    p.write_text(json.dumps({"id": "x/chair.glb", "captions": ["a chair", "a seat"]}) + "\n"
                 + json.dumps({"id": "lamp", "caption": "a lamp"}) + "\n")
    caps = load_captions(p)
    assert caps == {"x/chair": ["a chair", "a seat"], "lamp": ["a lamp"]}
    bad = tmp_path / "bad.csv"
    bad.write_text("name,words\nx,y\n")
    import pytest

    from gimdiff_cli.errors import InputError
    with pytest.raises(InputError, match="no id and caption columns"):
        load_captions(bad)


def test_interrupted_manifest_stays_readable(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.jsonl").write_text(json.dumps({"source": "a.glb", "status": "ok"}) + "\n{\"source\": \"b.gl")
    rows = read_manifest(out)
    assert list(rows) == ["a.glb"]


def test_kill_leaves_only_whole_files(tmp_path):
    import signal
    import time

    src = tmp_path / "in"
    for k in range(30):
        save(quad(offset=(k, 0, 0)), src / f"q{k:02d}.glb")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "gimdiff_cli", "convert", str(src), "-o", str(out),
                             "--resolution", "256"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(read_manifest(out)) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    lines = (out / "manifest.jsonl").read_text().splitlines()
    assert 3 <= len(lines) < 30
    for line in lines:
        json.loads(line)  # every line whole
    for npz in out.glob("*.npz"):
        load_gim(npz)  # every output whole
    # A killed writer may leave a hidden temporary file; once it is stale, the next run removes it.
    stale = out / f".q99.npz.{proc.pid}-abcd.tmp"
    stale.write_bytes(b"partial")
    os.utime(stale, (time.time() - 600, time.time() - 600))
    run_batch(src, out, resolution=32)
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "stale temporaries removed"
    assert len(read_manifest(out)) == 30


linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the workers are forked (and die with their parent) on Linux")


@linux_only
def test_a_hung_or_killed_input_is_recorded_and_the_batch_goes_on(tmp_path, monkeypatch):
    """Every input converts in a child process: one that hangs past the time limit is stopped,
    one whose process is killed (a crash in a C library, the out-of-memory killer) is recorded
    with the signal, and the others convert in fresh processes."""
    import gimdiff_cli.convert.pipeline as pipeline

    real = pipeline.convert_mesh

    def misbehaving(path, **kw):
        if Path(path).name == "hang.glb":
            time.sleep(3600)
        if Path(path).name == "killed.glb":
            os.kill(os.getpid(), signal.SIGKILL)
        return real(path, **kw)

    monkeypatch.setattr(pipeline, "convert_mesh", misbehaving)  # forked workers inherit it
    others = set(multiprocessing.active_children())
    src = tmp_path / "in"
    for name in ("a", "hang", "killed", "z"):
        save(quad(), src / f"{name}.glb")
    start = time.monotonic()
    summary = run_batch(src, tmp_path / "out", resolution=32, workers=2, timeout=3)
    assert time.monotonic() - start < 60
    rows = {r["source"]: r for r in summary.rows}
    assert rows["a.glb"]["status"] == rows["z.glb"]["status"] == "ok"
    assert rows["hang.glb"]["status"] == "error" and rows["hang.glb"]["seconds"] >= 3
    assert rows["hang.glb"]["reason"] == f"{src / 'hang.glb'}: timed out after 3 s (stopped)"
    assert rows["killed.glb"]["reason"] == f"{src / 'killed.glb'}: the converting process died (signal SIGKILL)"
    assert (summary.ok, summary.errors, summary.exit_code) == (2, 2, 1)
    assert set(multiprocessing.active_children()) <= others, "no worker outlives the batch"
    assert read_manifest(tmp_path / "out")["hang.glb"]["status"] == "error"


@linux_only
def test_a_worker_dies_with_a_killed_batch(tmp_path):
    src = tmp_path / "in"
    save(quad(), src / "hang.glb")
    pid_file = tmp_path / "worker.pid"
    code = f"""
import os, time
from pathlib import Path
import gimdiff_cli.convert.pipeline as pipeline
def hang(path, **kw):
    Path({str(pid_file)!r}).write_text(str(os.getpid()))
    time.sleep(3600)
pipeline.convert_mesh = hang
from gimdiff_cli.convert.batch import run_batch
run_batch(Path({str(src)!r}), Path({str(tmp_path / "out")!r}), resolution=32)
"""
    batch = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(REPO)})
    deadline = time.time() + 60
    while not pid_file.is_file() and time.time() < deadline:
        time.sleep(0.05)
    worker = int(pid_file.read_text())
    batch.kill()
    batch.wait()
    deadline = time.time() + 10
    while _running(worker) and time.time() < deadline:
        time.sleep(0.05)
    assert not _running(worker), "the hung worker went with its batch"


def test_the_command_default_time_limit_is_the_batch_default():
    from gimdiff_cli.cli.convert import convert
    from gimdiff_cli.convert.batch import DEFAULT_TIMEOUT

    assert next(p.default for p in convert.params if p.name == "timeout") == DEFAULT_TIMEOUT
    out = cli("convert", REPO, "-o", REPO / "never-written", "--timeout", "-1")
    assert out.returncode == 2 and "'--timeout': -1.0 is not in the range x>=0" in out.stderr


def _running(pid: int) -> bool:
    """True while `pid` exists and is not a zombie (an orphan's parent may not reap it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@linux_only
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_kill_stops_the_batch_and_its_workers(tmp_path, sig):
    """Ctrl-C (SIGINT to the whole process group) or `kill` (SIGTERM to the command): exit 130,
    one line, whole manifest rows, and no worker left running."""
    src = tmp_path / "in"
    for k in range(60):  # far more than convert before the signal, on any machine
        save(quad(offset=(k, 0, 0)), src / f"q{k:02d}.glb")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "gimdiff_cli", "convert", str(src), "-o", str(out), "--resolution", "512",
                             "--workers", "2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(read_manifest(out)) < 2:
        time.sleep(0.05)
    workers = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
    assert len(workers) == 2
    os.killpg(proc.pid, sig) if sig == signal.SIGINT else proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.decode().strip().splitlines()[-1] == "gimdiff: error: interrupted"
    deadline = time.time() + 10
    while any(_running(w) for w in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(_running(w) for w in workers), "the workers stopped with the batch"
    for line in (out / "manifest.jsonl").read_text().splitlines():
        json.loads(line)
