"""Slot layouts (convert/slots.py): one fixed atlas layout for a group of objects."""

from __future__ import annotations

import numpy as np
import pytest

from gimdiff_cli.convert.slots import (SlotTemplate, apply_template, best_turns, chart_info, fit_template,
                                       load_templates, save_templates, turned_axes)
from gimdiff_cli.errors import InputError
from gimdiff_cli.gim.image import GeometryImage
from gimdiff_cli.mesh import extract_mesh

RES = 96


def plane_chart(xyz, chart, cid, box, origin, du, dv, turn=0):
    """Paint chart `cid` into the (y0, x0, h, w) box: a planar patch origin + x du + y dv in the
    chart's own pixel frame, then turned by np.rot90(k=turn) in the image."""
    y0, x0, h, w = box
    hh, ww = (w, h) if turn % 2 else (h, w)  # the unturned patch's size
    yy, xx = np.mgrid[0:hh, 0:ww].astype(np.float64)
    p = np.asarray(origin) + xx[..., None] * np.asarray(du) + yy[..., None] * np.asarray(dv)
    p = np.rot90(p, turn)
    xyz[y0:y0 + h, x0:x0 + w] = p
    chart[y0:y0 + h, x0:x0 + w] = cid


def gim_of(charts, res=RES):
    """charts: [(box, origin, du, dv, turn, rgb)] -> GeometryImage (chart ids in list order)."""
    xyz = np.zeros((res, res, 3))
    chart = np.full((res, res), -1, np.int32)
    albedo = np.zeros((res, res, 3), np.uint8)
    for cid, (box, origin, du, dv, turn, rgb) in enumerate(charts):
        plane_chart(xyz, chart, cid, box, origin, du, dv, turn)
        y0, x0, h, w = box
        albedo[y0:y0 + h, x0:x0 + w] = rgb
    mask = chart >= 0
    return GeometryImage(xyz=xyz.astype(np.float32), mask=mask, albedo=albedo, chart=np.where(mask, chart, -1))


# A "table": a top (large horizontal plane high up) and a leg (thin vertical strip below it).
TOP = ((-0.5, 0.4, -0.5), (0.02, 0, 0), (0, 0, 0.02))         # 50 x 50 px -> 1 x 1 units
LEG = ((-0.02, -0.5, 0.0), (0.01, 0, 0), (0, 0.02, 0))        # 4 x 45 px -> 0.04 x 0.9 units


def table(swap=False, turn_top=0, leg_height=45):
    top = ((2, 2, 50, 50), *TOP, turn_top, (200, 10, 10))
    leg = ((2, 70, leg_height, 4) if not swap else (2, 60, leg_height, 4), *LEG, 0, (10, 10, 200))
    if swap:
        top = ((40, 2, 50, 50), *TOP, turn_top, (200, 10, 10))
    return gim_of([leg, top] if swap else [top, leg])


def test_chart_info_measures_centroid_extent_axes_and_size():
    info = chart_info(table())
    top, leg = info.desc
    assert np.allclose(top[:3], [-0.01, 0.4, -0.01], atol=1e-6) and np.allclose(top[3:], [0.98, 0, 0.98], atol=1e-6)
    assert np.allclose(info.axes[0], [[1, 0, 0], [0, 0, 1]]) and np.allclose(info.axes[1], [[1, 0, 0], [0, 1, 0]])
    assert np.allclose(info.size[0], [1.0, 1.0]) and np.allclose(info.size[1], [0.04, 0.9])


def test_turned_axes_follow_np_rot90():
    """The turn algebra matches what np.rot90 does to a chart's steps, for every k."""
    g = table()
    base = chart_info(g).axes[0]
    for k in range(4):
        turned = gim_of([((2, 2, 50, 50), *TOP, k, (1, 2, 3))])
        assert np.allclose(chart_info(turned).axes[0], turned_axes(base)[k], atol=1e-9)
        assert best_turns(chart_info(turned).axes, base[None])[0] == (-k) % 4


def test_template_puts_the_same_part_in_the_same_slot_whatever_the_source_layout():
    """Two tables packed differently (ids swapped, top turned) land in one layout: same masks,
    and the top's pixels hold the same positions."""
    a, b = table(), table(swap=True, turn_top=1, leg_height=40)
    tpl = fit_template([chart_info(a), chart_info(b)], 64, gap=4)
    assert tpl.num_slots == 2
    sa, sb = apply_template(a, tpl), apply_template(b, tpl)
    assert sa.resolution == (64, 64) and sa.meta["layout"] == {"kind": "slots", "slots": 2}
    assert np.array_equal(sa.chart, sb.chart)
    top = sa.chart == sa.chart[sa.mask & (sa.albedo[..., 0] == 200)][0]
    assert np.allclose(sa.xyz[top], sb.xyz[top], atol=1e-5)  # turned back: same position at each pixel
    assert (sb.albedo[top] == (200, 10, 10)).all()


def test_stretch_stays_on_the_surface_spans_the_chart_and_keeps_winding():
    g = table()
    tpl = fit_template([chart_info(g)], 64, gap=4)
    s = apply_template(g, tpl)
    for rgb, (origin, du, dv) in (((200, 10, 10), TOP), ((10, 10, 200), LEG)):
        sel = s.mask & (s.albedo == rgb).all(-1)
        p = s.xyz[sel].astype(np.float64)
        src = g.xyz[g.mask & (g.albedo == rgb).all(-1)]
        normal = np.cross(du, dv)
        assert np.abs((p - origin) @ normal).max() < 1e-6  # on the plane
        lo, hi = src.min(0), src.max(0)
        assert (p >= lo - 1e-6).all() and (p <= hi + 1e-6).all()  # within the chart
        span = (p.max(0) - p.min(0)) / np.maximum(hi - lo, 1e-12)
        assert span[np.abs(hi - lo) > 1e-9].min() > 0.85  # stretched over (nearly) all of it
    # Outward normals are kept: the top faces the same way as in the source mesh (no mirroring).
    n_src = _normal_y(extract_mesh(g))
    n_slot = _normal_y(extract_mesh(s))
    assert np.sign(n_src) == np.sign(n_slot) != 0


def _normal_y(mesh):
    part = max(mesh.parts, key=lambda p: len(p.faces))
    v, f = part.vertices, part.faces
    return float(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).sum(0)[1])


def test_thin_charts_get_pixels_across():
    """The leg is 25x narrower than the top: at the top's scale its box is 4 px wide (2.2 px and
    the pixel-centre rule); grown, it is at least min_across pixels wide, and so is the leg."""
    g = table()
    for across in (8.0, 12.0):
        tpl = fit_template([chart_info(g)], 64, gap=4, min_across=across)
        w = tpl.rects[:, 2:] - tpl.rects[:, :2]
        assert w.min() >= across
        s = apply_template(g, tpl)
        leg = s.mask & (s.albedo == (10, 10, 200)).all(-1)
        assert min(leg.any(0).sum(), leg.any(1).sum()) >= across
    natural = fit_template([chart_info(g)], 64, gap=4, min_across=0.0)
    assert (natural.rects[:, 2:] - natural.rects[:, :2]).min() <= 4


def test_slots_keep_the_gap():
    g = table()
    tpl = fit_template([chart_info(g)], 64, gap=4)
    (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = tpl.rects
    apart = max(bx0 - ax1, ax0 - bx1, by0 - ay1, ay0 - by1)
    assert apart >= 4


def test_empty_slots_stay_empty_and_extra_charts_are_dropped_smallest_first():
    leg_only = gim_of([((2, 70, 45, 4), *LEG, 0, (10, 10, 200))])
    tpl = fit_template([chart_info(table())], 64, gap=4)
    s = apply_template(leg_only, tpl)
    assert len(np.unique(s.chart[s.mask])) == 1 and "dropped" not in s.meta["layout"]
    one = fit_template([chart_info(leg_only)], 64, gap=4)
    s = apply_template(table(), one)  # two charts, one slot: the top (2,500 px) stays, the leg (180 px) goes
    assert s.meta["layout"]["dropped"] == 1
    assert s.meta["layout"]["dropped_share"] == pytest.approx(180 / 2680, abs=1e-6)
    assert (s.albedo[s.mask] == (200, 10, 10)).all()
    with pytest.raises(InputError, match="at least one object"):
        fit_template([], 64)


def test_templates_round_trip_through_json_and_bad_files_name_themselves(tmp_path):
    tpl = fit_template([chart_info(table())], 64, gap=4)
    path = save_templates({"table": tpl}, tmp_path / "slots.json")
    back = load_templates(path)["table"]
    assert np.array_equal(back.rects, tpl.rects) and np.allclose(back.axes, tpl.axes, atol=1e-6)
    assert np.array_equal(apply_template(table(), back).chart, apply_template(table(), tpl).chart)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.json: cannot read slot templates"):
        load_templates(bad)
    bad.write_text('{"table": {"resolution": 64, "desc": [[0,0,0,0,0,0]], "axes": [[[1,0,0],[0,1,0]]], '
                   '"rects": [[0, 0, 80, 10]]}}')
    with pytest.raises(InputError, match="bad.json: table: a slot rectangle lies outside"):
        load_templates(bad)
    assert isinstance(SlotTemplate.from_json(tpl.to_json()), SlotTemplate)


def _batch_folder(folder, gims):
    """A `convert` batch folder: name -> GIM written with a manifest row holding captions."""
    import json

    from gimdiff_cli.gim import save_gim

    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, gim in gims.items():
        save_gim(gim, folder / f"{name}.npz")
        rows.append({"source": f"{name}.glb", "output": str(folder / f"{name}.npz"), "status": "ok",
                     "captions": [f"a {name.split('_')[0]}"]})
    rows.append({"source": "broken_0000.glb", "output": None, "status": "error", "reason": "no faces"})
    (folder / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_slot_folder_lays_out_a_batch_folder_by_group_for_training(tmp_path):
    from gimdiff_cli.convert.slots import slot_folder
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.train.data import read_items
    from gimdiff_cli.train.default_data import category_of

    lamp = gim_of([((2, 2, 40, 4), *LEG, 0, (9, 9, 9))])
    _batch_folder(tmp_path / "high", {"table_0000": table(), "table_0001": table(swap=True, turn_top=3),
                                      "lamp_0000": lamp})
    templates = slot_folder(tmp_path / "high", tmp_path / "slots", category_of, resolution=64)
    assert sorted(templates) == ["lamp", "table"] and templates["table"].num_slots == 2
    assert sorted(load_templates(tmp_path / "slots" / "slots.json")) == ["lamp", "table"]
    items = read_items(tmp_path / "slots")  # what `gimdiff train` reads: the failed row is left out
    assert [(i.path.name, i.captions) for i in items] == [("lamp_0000.npz", ("a lamp",)),
                                                         ("table_0000.npz", ("a table",)),
                                                         ("table_0001.npz", ("a table",))]
    a, b = (load_gim(tmp_path / "slots" / f"table_000{k}.npz") for k in (0, 1))
    assert a.resolution == (64, 64) and np.array_equal(a.chart, b.chart)
    # A held-out folder laid out with the training templates; a group they lack is named.
    _batch_folder(tmp_path / "held", {"table_0007": table(leg_height=30), "car_0000": lamp})
    with pytest.raises(InputError, match="group 'car' has no slot template"):
        slot_folder(tmp_path / "held", tmp_path / "held_slots", category_of, 64, templates=templates)
    with pytest.raises(InputError, match="no converted GIMs"):
        slot_folder(tmp_path / "slots_missing", tmp_path / "x", category_of, 64)


def test_default_data_writes_a_slotted_training_folder(tmp_path):
    """`default_data --layout slots` on one synth object a category: every object slotted at 64 px
    from its 256 px conversion, one template a category, captions kept."""
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.synth.categories import CATEGORIES
    from gimdiff_cli.train.data import read_items
    from gimdiff_cli.train.default_data import make_default_data

    paths = make_default_data(tmp_path, per_category=1, workers=1, layout="slots")
    items = read_items(paths["gims_slots"])
    assert len(items) == len(CATEGORIES) and all(i.captions for i in items)
    assert sorted(load_templates(paths["gims_slots"] / "slots.json")) == sorted(CATEGORIES)
    gim = load_gim(items[0].path)
    assert gim.resolution == (64, 64) and gim.meta["layout"]["kind"] == "slots"
    assert load_gim(tmp_path / "gims256" / items[0].path.name).resolution == (256, 256)
    with pytest.raises(ValueError, match="layout 'grid'"):
        make_default_data(tmp_path, per_category=1, workers=1, layout="grid")


def test_core_slots_take_the_usual_charts_extra_slots_only_the_extras():
    """Tables of two charts (top, leg) and one with a shelf too. A table whose top is small and low
    is nearer the shelf's slot than the top's: without the core penalty it takes the shelf's slot
    (a layout of its own), with it the top's, as every two-chart table does."""
    shelf = ((60, 2, 20, 20), (-0.2, 0.0, -0.2), (0.02, 0, 0), (0, 0, 0.02), 0, (10, 200, 10))
    top = ((2, 2, 50, 50), *TOP, 0, (200, 10, 10))
    leg = ((2, 70, 45, 4), *LEG, 0, (10, 10, 200))
    groups = [table(), table(), table(), gim_of([top, leg, shelf])]
    low_top = ((2, 2, 26, 26), (-0.25, 0.1, -0.25), (0.02, 0, 0), (0, 0, 0.02), 0, (200, 10, 10))
    odd = gim_of([low_top, leg])
    for penalty, same in ((0.0, False), (1.0, True)):
        tpl = fit_template([chart_info(g) for g in groups], 64, gap=4, core_penalty=penalty)
        assert tpl.num_slots == 3 and (np.sort(tpl.penalty) == [0.0, 0.0, penalty]).all()
        usual, s = apply_template(table(), tpl), apply_template(odd, tpl)
        red = (200, 10, 10)
        assert np.array_equal(usual.mask & (usual.albedo == red).all(-1), s.mask & (s.albedo == red).all(-1)) == same
