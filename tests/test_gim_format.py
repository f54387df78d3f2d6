import json
import zipfile

import numpy as np
import pytest

from conftest import grid_gim
from gimdiff_cli.errors import InputError
from gimdiff_cli.gim import FORMAT_VERSION, GeometryImage, load_gim, save_gim


def arrays(gim):
    return {"xyz": gim.xyz, "mask": gim.mask, "albedo": gim.albedo, "chart": gim.chart}


def write_npz(path, **arrs):
    np.savez(path, **arrs)
    return path


def test_save_load_round_trip(tmp_path):
    gim = grid_gim(17, 23, chart_cols=3, gap=2)
    path = save_gim(gim, tmp_path / "a.npz")
    back = load_gim(path)
    for key, value in arrays(gim).items():
        got = getattr(back, key)
        assert got.dtype == value.dtype and np.array_equal(got, value), key
    assert back.meta["format_version"] == FORMAT_VERSION
    assert back.meta["resolution"] == [17, 23]
    assert back.meta["source"] == "grid_gim"
    assert back.resolution == (17, 23) and len(back.chart_ids) == 3
    lo, hi = back.bbox()
    assert np.all(lo <= hi)


def test_from_mask_components():
    gim = grid_gim(8, 12, chart_cols=2, gap=1)
    g2 = GeometryImage.from_mask_components(gim.xyz, gim.mask, gim.albedo)
    assert set(np.unique(g2.chart)) == {-1, 0, 1}
    assert np.array_equal(g2.chart >= 0, gim.mask)


@pytest.mark.parametrize("key, value, message", [
    ("xyz", lambda g: g.xyz.astype(np.float64), "xyz has dtype float64"),
    ("xyz", lambda g: g.xyz[..., :2], r"xyz has shape \(6, 9, 2\)"),
    ("mask", lambda g: g.mask.astype(np.uint8), "mask has dtype uint8"),
    ("albedo", lambda g: g.albedo[:5], "albedo is 5x9 pixels but mask is 6x9"),
    ("chart", lambda g: g.chart.astype(np.int64), "chart has dtype int64"),
    ("chart", lambda g: np.where(g.mask, g.chart, 0).astype(np.int32), "outside the mask with an id other than -1"),
    ("chart", lambda g: np.where(g.mask, -3, -1).astype(np.int32), "inside the mask with a negative id"),
])
def test_validation_names_file_key_and_problem(tmp_path, key, value, message):
    gim = grid_gim(6, 9, chart_cols=2, gap=1)
    arrs = arrays(gim)
    arrs[key] = value(gim)
    path = write_npz(tmp_path / "bad.npz", **arrs)
    with pytest.raises(InputError, match=message) as e:
        load_gim(path)
    assert str(e.value).startswith(str(path))


def test_non_finite_positions_only_matter_inside_the_mask(tmp_path):
    gim = grid_gim(6, 9, chart_cols=2, gap=1)
    arrs = arrays(gim)
    xyz = arrs["xyz"].copy()
    xyz[~gim.mask] = np.nan  # outside: fine
    arrs["xyz"] = xyz
    load_gim(write_npz(tmp_path / "ok.npz", **arrs))
    xyz[2, 1] = [np.inf, 0, 0]
    with pytest.raises(InputError, match=r"1 non-finite positions inside the mask \(first at row 2, column 1\)"):
        load_gim(write_npz(tmp_path / "bad.npz", **arrs))


def test_missing_key_and_bad_files(tmp_path):
    gim = grid_gim(4, 4)
    arrs = arrays(gim)
    del arrs["albedo"]
    with pytest.raises(InputError, match="missing array 'albedo'"):
        load_gim(write_npz(tmp_path / "m.npz", **arrs))
    with pytest.raises(InputError, match="no such file"):
        load_gim(tmp_path / "nothing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(InputError, match="not a readable .npz"):
        load_gim(tmp_path / "junk.npz")
    # Object arrays would need pickle: refused, never unpickled.
    np.savez(tmp_path / "pickle.npz", xyz=np.array([object()], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="cannot be loaded safely"):
        load_gim(tmp_path / "pickle.npz")


@pytest.mark.parametrize("meta, message", [
    ("{not json", "meta is not valid JSON"),
    ("[1, 2]", "meta is a JSON list"),
    (json.dumps({"format_version": FORMAT_VERSION + 1}), "newer than this gimdiff reads"),
])
def test_bad_meta(tmp_path, meta, message):
    path = write_npz(tmp_path / "meta.npz", **arrays(grid_gim(4, 4)), meta=np.array(meta))
    with pytest.raises(InputError, match=message):
        load_gim(path)


def test_saved_file_is_a_plain_npz_without_pickles(tmp_path):
    path = save_gim(grid_gim(5, 5), tmp_path / "g.npz")
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == ["albedo.npy", "chart.npy", "mask.npy", "meta.npy", "xyz.npy"]
        for name in z.namelist():
            header = z.read(name)[:128]
            assert b"'O'" not in header and b"|O" not in header, name
    with np.load(path, allow_pickle=False) as npz:
        assert json.loads(str(npz["meta"]))["format_version"] == FORMAT_VERSION
