"""GLB and OBJ output opens in Blender with its parts, UVs and texture (runs where blender is installed)."""

import os
import re
import shutil
import subprocess

import pytest

from conftest import REPO
from exporters import export_mesh
from gimdiff_cli.gim import load_gim
from gimdiff_cli.mesh import extract_mesh

BLENDER = shutil.which("blender")


@pytest.mark.skipif(BLENDER is None, reason="blender is not installed")
@pytest.mark.parametrize("suffix", [".glb", ".obj"])
def test_blender_imports_parts_uvs_and_texture(tmp_path, suffix):
    mesh = extract_mesh(load_gim(REPO / "examples" / "mushroom.npz"))
    path = export_mesh(mesh, tmp_path / f"mushroom{suffix}")[-1]
    out = subprocess.run([BLENDER, "-b", "--factory-startup", "--python", str(REPO / "tests" / "blender" / "import_check.py"),
                          "--", str(path)], capture_output=True, text=True, timeout=300, env=_system_python_env())
    line = next((l for l in out.stdout.splitlines() if l.startswith("RESULT")), None)
    assert line is not None, out.stdout[-2000:] + out.stderr[-2000:]
    assert "objects 3 ['part_000', 'part_001', 'part_002']" in line
    assert f"faces {mesh.num_faces}" in line and "uv True" in line
    assert re.search(r"textures \['[^']+'\]", line), line


def _system_python_env() -> dict:
    """Blender embeds the system Python and finds its library through PATH: a pyenv or venv
    interpreter first on PATH (as under pytest) would make it load that one's stdlib, without
    Blender's numpy."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYENV", "PYTHON", "VIRTUAL_ENV"))}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if ".pyenv" not in p and "venv" not in p)
    return env
