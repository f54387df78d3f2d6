import numpy as np
import pytest

from conftest import REPO
from gimdiff_cli.convert.metrics import surface_distance
from gimdiff_cli.gim import load_gim
from gimdiff_cli.mesh import extract_mesh
from gimdiff_cli.mesh.decimate import face_budgets
from gimdiff_cli.mesh.stitch import open_boundary_length


def test_budgets_are_proportional_and_never_exceed():
    b = face_budgets(np.array([1000, 10, 3000, 7]), 500)
    assert b.sum() <= 500 and b.sum() >= 497
    assert b[2] > 2.5 * b[0] and b[1] <= 10
    assert np.array_equal(face_budgets(np.array([5, 6]), 100), [5, 6])


@pytest.fixture(scope="module")
def mushroom():
    return load_gim(REPO / "examples" / "mushroom.npz")


@pytest.mark.parametrize("budget", [5000, 800])
def test_decimation_meets_the_budget_keeps_shape_uvs_and_seams(mushroom, budget):
    full = extract_mesh(mushroom, stitch=True)
    small = extract_mesh(mushroom, stitch=True, max_faces=budget)
    assert small.num_faces <= budget and small.num_faces > 0.8 * budget
    assert [p.name for p in small.parts] == [p.name for p in full.parts]
    a, b = full.merged().parts[0], small.merged().parts[0]
    d = surface_distance(a.vertices.astype(np.float64), a.faces, b.vertices.astype(np.float64), b.faces, samples=20000)
    assert d["symmetric_pct_diag"] < 1.0, d
    for part in small.parts:
        assert part.uv is not None and part.uv.min() >= 0 and part.uv.max() <= 1
        np.testing.assert_allclose(np.linalg.norm(part.normals, axis=1), 1, atol=1e-5)
    # Borders are kept where the budget allows, so stitched seams stay closed; a small budget
    # simplifies borders too and the seams are zippered again: still far below unstitched.
    unstitched = extract_mesh(mushroom).merged().parts[0]
    limit = 1.05 if budget >= 5000 else 0.8
    ref = open_boundary_length(a.vertices, a.faces) if budget >= 5000 else open_boundary_length(unstitched.vertices, unstitched.faces)
    assert open_boundary_length(b.vertices, b.faces) <= limit * ref


def test_decimated_texture_still_maps(mushroom):
    """Colours sampled through the decimated mesh's UVs match the source atlas at its vertices."""
    small = extract_mesh(mushroom, max_faces=2000)
    from gimdiff_cli.mesh.texture import sample_texture

    h, w = mushroom.resolution
    for part in small.parts:
        rgb = sample_texture(mushroom.albedo, part.uv.astype(np.float64))
        # The atlas colour at each kept vertex's texel equals the albedo of a nearby surface point.
        i = np.clip(((1 - part.uv[:, 1]) * h).astype(int), 0, h - 1)
        j = np.clip((part.uv[:, 0] * w).astype(int), 0, w - 1)
        assert mushroom.mask[i, j].mean() > 0.99
        assert np.abs(rgb - mushroom.albedo[i, j]).mean() < 20
