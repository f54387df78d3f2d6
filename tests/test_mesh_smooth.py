import numpy as np
import pytest

from conftest import grid_gim
from gimdiff_cli.mesh import extract_mesh
from gimdiff_cli.mesh.smooth import smooth_gim, smooth_positions

N = 48
I, J = np.mgrid[0:N, 0:N].astype(np.float64)
S = 1.0 / N  # pixel spacing


def affine(i, j):
    return np.stack([0.3 + 0.9 * j * S, -0.2 + 0.4 * j * S + 0.7 * i * S, 0.1 - 0.5 * i * S], -1)


def fold_xyz():
    """Two planes at 90 degrees meeting along column N // 2 (x <= 0 lies flat, x >= 0 stands up)."""
    u = J - N // 2
    return np.stack([np.minimum(u, 0) * S, np.maximum(u, 0) * S, I * S], -1)


def plane_normal(points):
    return np.linalg.svd(points - points.mean(0), full_matrices=False)[2][2]


def blob_mask():
    """A disc with a notch, a lone pixel and a one-pixel line: borders, corners, singular fits."""
    mask = (I - N / 2) ** 2 + (J - N / 2) ** 2 < (0.4 * N) ** 2
    mask[N // 2 - 3:N // 2 + 3, N // 2:] = False
    mask[2, 2] = True
    mask[N - 2, 5:20] = True
    return mask


@pytest.mark.parametrize("radius", [2, 4])
def test_affine_charts_are_unchanged_including_borders_and_corners(radius):
    xyz = affine(I, J).astype(np.float32)
    for mask in (np.ones((N, N), bool), blob_mask()):
        out = smooth_positions(xyz, mask, None, iterations=3, radius=radius)
        np.testing.assert_allclose(out[mask], xyz[mask], atol=1e-6)
    # Square charts side by side, each its own affine map: corners of every chart stay put.
    chart = ((I // 12) * 4 + J // 12).astype(np.int32)
    xyz = (affine(I, J) + chart[..., None] * np.array([0.0, 0.0, 0.3])).astype(np.float32)
    out = smooth_positions(xyz, np.ones((N, N), bool), chart, iterations=2, radius=radius)
    np.testing.assert_allclose(out, xyz, atol=1e-6)


def test_noisy_plane_moves_much_closer_to_the_plane():
    rng = np.random.default_rng(0)
    clean = affine(I, J)
    normal = plane_normal(clean.reshape(-1, 3))
    noisy = clean + rng.normal(scale=0.5 * S, size=clean.shape)
    out = smooth_positions(noisy.astype(np.float32), np.ones((N, N), bool), None, iterations=2)
    before = np.sqrt(np.mean(((noisy - clean) @ normal) ** 2))
    after = np.sqrt(np.mean(((out - clean) @ normal) ** 2))
    assert after < 0.35 * before, (before / S, after / S)


def test_a_fold_keeps_its_crease():
    clean = fold_xyz()
    mask = np.ones((N, N), bool)
    # Noise-free: pixels two or more away from the fold are exactly kept, the fold line nearly.
    out = smooth_positions(clean.astype(np.float32), mask)
    u = J - N // 2
    np.testing.assert_allclose(out[abs(u) >= 2], clean[abs(u) >= 2], atol=1e-6)
    assert np.abs(out - clean).max() < 0.1 * S
    noisy = clean + np.random.default_rng(1).normal(scale=0.5 * S, size=clean.shape)
    out = smooth_positions(noisy.astype(np.float32), mask).astype(np.float64)
    left, right = u < -4, u > 4
    angle = np.degrees(np.arccos(abs(plane_normal(out[left]) @ plane_normal(out[right]))))
    assert abs(angle - 90) < 3, angle
    # Away from the fold, pixels lie on their own planes (y = 0 left, x = 0 right), less noisy.
    off = np.sqrt(np.mean(np.r_[out[left][:, 1], out[right][:, 0]] ** 2))
    assert off < 0.35 * 0.5 * S
    # The fold line itself is not pulled into the corner (a plain fit moves it ~0.75 spacings).
    fold = out[:, N // 2]
    assert abs(np.mean(fold[:, 1] - fold[:, 0]) / np.sqrt(2)) < 0.3 * S
    plain = smooth_positions(noisy.astype(np.float32), mask, crease_angle=180)[:, N // 2]
    assert np.mean(plain[:, 1] - plain[:, 0]) / np.sqrt(2) > 0.5 * S


def test_a_wider_window_removes_patch_scale_noise_and_keeps_a_fold():
    """The default model's generated GIMs are noisy at the scale of its 4 x 4 geometry patches
    (docs/default-model.md): each patch off by its own amount. A 9 x 9 window (radius 4, as the
    model ships) flattens that far better than the 5 x 5 one and still keeps a 90-degree fold."""
    rng = np.random.default_rng(0)
    clean = affine(I, J)
    normal = plane_normal(clean.reshape(-1, 3))
    steps = np.kron(rng.normal(scale=0.5 * S, size=(N // 4, N // 4)), np.ones((4, 4)))  # one offset per patch
    noisy = (clean + steps[..., None] * normal).astype(np.float32)
    mask = np.ones((N, N), bool)

    def off_plane(out):
        return np.sqrt(np.mean(((out - clean) @ normal) ** 2))

    narrow, wide = (off_plane(smooth_positions(noisy, mask, radius=r)) for r in (2, 4))
    assert wide < 0.8 * narrow and wide < 0.55 * off_plane(noisy), (narrow / S, wide / S)  # 0.65, 0.45
    fold = fold_xyz()
    out = smooth_positions(fold.astype(np.float32), mask, radius=4)
    u = J - N // 2
    np.testing.assert_allclose(out[abs(u) >= 4], fold[abs(u) >= 4], atol=1e-6)
    assert np.abs(out - fold).max() < 0.4 * S  # the fold line rounds by a third of a spacing (0.05 at radius 2)
    noisy = fold + rng.normal(scale=0.5 * S, size=fold.shape)
    out = smooth_positions(noisy.astype(np.float32), mask, radius=4).astype(np.float64)
    angle = np.degrees(np.arccos(abs(plane_normal(out[u < -6]) @ plane_normal(out[u > 6]))))
    assert abs(angle - 90) < 3, angle


def test_charts_touching_in_the_image_never_mix():
    rng = np.random.default_rng(2)
    xyz = (affine(I, J) + rng.normal(scale=0.5 * S, size=(N, N, 3))).astype(np.float32)
    chart = np.where(J < N // 2, 0, 7).astype(np.int32)
    mask = np.ones((N, N), bool)
    out = smooth_positions(xyz, mask, chart)
    other = xyz.copy()
    other[chart == 7] = rng.normal(size=(int((chart == 7).sum()), 3))  # chart 7 changed arbitrarily
    out2 = smooth_positions(other, mask, chart)
    np.testing.assert_array_equal(out[chart == 0], out2[chart == 0])
    # Chart 0 alone, with chart 7 masked out, smooths the same way.
    alone = smooth_positions(xyz, chart == 0, np.where(chart == 0, 0, -1))
    np.testing.assert_allclose(alone[chart == 0], out[chart == 0], atol=1e-7)


def test_invalid_pixels_shapes_and_dtypes_are_kept():
    mask = blob_mask()
    xyz = (affine(I, J) + np.random.default_rng(3).normal(scale=S, size=(N, N, 3))).astype(np.float32)
    xyz[~mask] = np.nan
    xyz[0, 0] = 5.0  # invalid pixel with an arbitrary value
    mask[0, 0] = False
    out = smooth_positions(xyz, mask, np.where(mask, 0, -1).astype(np.int32))
    assert out.shape == xyz.shape and out.dtype == np.float32
    np.testing.assert_array_equal(out[~mask], xyz[~mask])  # NaNs and all
    assert np.isfinite(out[mask]).all() and not np.array_equal(out[mask], xyz[mask])
    assert out[2, 2].tolist() == xyz[2, 2].tolist(), "a lone pixel keeps its position"
    np.testing.assert_array_equal(smooth_positions(xyz, mask, iterations=0), xyz)
    gim = grid_gim(20, 30, chart_cols=2, gap=1)
    smoothed = smooth_gim(gim)
    assert np.array_equal(smoothed.mask, gim.mask) and np.array_equal(smoothed.chart, gim.chart)
    assert np.array_equal(smoothed.albedo, gim.albedo) and smoothed.xyz.dtype == np.float32


def test_jumps_are_not_smeared():
    xyz = affine(I, J)
    xyz[:, N // 2:] += [0.0, 0.0, 0.5]  # one chart whose right half jumps 24 spacings away
    out = smooth_positions(xyz.astype(np.float32), np.ones((N, N), bool))
    np.testing.assert_allclose(out, xyz, atol=1e-6)


def test_extract_mesh_smooth_option():
    gim = grid_gim(24, 24)
    noisy = gim.xyz + np.random.default_rng(4).normal(scale=0.3 / 24, size=gim.xyz.shape).astype(np.float32)
    from dataclasses import replace

    gim = replace(gim, xyz=noisy)
    raw, smooth = extract_mesh(gim), extract_mesh(gim, smooth=2)
    assert raw.num_faces == smooth.num_faces and raw.num_vertices == smooth.num_vertices
    assert not np.array_equal(raw.parts[0].vertices, smooth.parts[0].vertices)
    assert np.array_equal(raw.parts[0].uv, smooth.parts[0].uv)
    # The crease test reaches the smoother: without it (180) a fold rounds, with the default it stays.
    fold = replace(gim, xyz=fold_xyz().astype(np.float32)[:24, 12:36], mask=np.ones((24, 24), bool),
                   chart=np.zeros((24, 24), np.int32))
    off = []  # each vertex's distance to the fold's two half-planes, x <= 0 = y and x = 0 <= y
    for angle in (45, 180):
        x, y = extract_mesh(fold, smooth=2, smooth_crease_angle=angle).parts[0].vertices[:, :2].T
        corner = np.hypot(x, y)
        off.append(np.minimum(np.where(x <= 0, abs(y), corner), np.where(y >= 0, abs(x), corner)).max() / S)
    assert off[0] < 0.1 < 0.3 < off[1], off
