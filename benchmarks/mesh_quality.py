"""Mesh hygiene, crack closing, diagonal rules and polygon budgets on GIMs converted from the shared meshes.

    python benchmarks/mesh_quality.py [--resolutions 256,512,768] [--only DamagedHelmet,spot]
        [--samples 30000] [--seeds 1] [--faces 5000] [--rules] [--work DIR]

For every mesh and resolution: convert it (as `gimdiff convert`; cached under --work), extract
the mesh back without and with stitching (normals off, everything else as `gimdiff extract`),
and measure
- hygiene (mesh/stitch.py `hygiene`): zero-area faces, unused vertices, and edges used by more
  than two faces once all parts are welded at equal positions (non-manifold), without and with
  stitching; targets: 0 everywhere;
- faces stitching turned: each stitched face against the unstitched face it lies in (texture
  space: moved vertices keep their UVs, new ones interpolate them), turned when their normals
  are 90 degrees or more apart (faces with no area on either side left out); target 0;
- the open-boundary length beyond the source's own (after welding equal positions) without and
  with stitching, and its reduction;
- the Chamfer distance to the source (convert/metrics.py `surface_distance`, % of the bounding
  box diagonal) without and with stitching (mean of --seeds sample sets: one set's noise is about
  +-2 % at 30000 samples); target: stitching costs at most 3 %;
- the normal error: the mean angle between the extracted surface's normal and the closest
  source triangle's at area-uniform samples, and the share of samples facing like the source;
- with --faces N > 0: faces, Chamfer and hygiene at `--max-faces N` (stitched);
- with --rules: Chamfer and normal error of every diagonal rule (mesh/triangulate.py DIAGONALS,
  unstitched), each rule's mean ratio to the shorter diagonal's (geometric mean over the rows)
  and how often it is the best.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _common import machine, table  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from gimdiff_cli.convert.batch import find_meshes  # noqa: E402
from gimdiff_cli.convert.load import load_mesh  # noqa: E402
from gimdiff_cli.convert.metrics import closest_point_on_triangles, surface_distance  # noqa: E402
from gimdiff_cli.convert.pipeline import convert_mesh  # noqa: E402
from gimdiff_cli.gim import load_gim, save_gim  # noqa: E402
from gimdiff_cli.mesh import extract_mesh  # noqa: E402
from gimdiff_cli.mesh.normals import face_normals  # noqa: E402
from gimdiff_cli.mesh.stitch import hygiene, open_boundary_length, stitch  # noqa: E402
from gimdiff_cli.mesh.triangulate import DEFAULT_DIAGONAL, DIAGONALS  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "meshes"


class Source:
    """A source mesh as triangles (F, 3, 3) in the GIM's unit box, with unit face normals and a
    KD-tree over dense area-uniform samples for finding the closest triangle to a point."""

    def __init__(self, path: Path, samples: int = 400_000):
        self.corners = load_mesh(path).corners
        self.vertices = self.corners.reshape(-1, 3)
        self.faces = np.arange(len(self.vertices)).reshape(-1, 3)
        n = face_normals(self.vertices, self.faces).astype(np.float64)
        area = np.linalg.norm(n, axis=1)
        self.normals = n / np.maximum(area, 1e-300)[:, None]
        rng = np.random.default_rng(0)
        live = np.flatnonzero(area > 0)
        cdf = np.cumsum(area[live])
        self.sample_face = live[np.minimum(np.searchsorted(cdf, rng.random(samples) * cdf[-1]), len(live) - 1)]
        s, r = np.sqrt(rng.random(samples))[:, None], rng.random(samples)[:, None]
        c = self.corners[self.sample_face]
        self.tree = cKDTree((1 - s) * c[:, 0] + s * (1 - r) * c[:, 1] + s * r * c[:, 2])

    def closest_face(self, points: np.ndarray, k: int = 12) -> np.ndarray:
        """(N,) the source triangle closest to each point among those of its k nearest samples."""
        _, j = self.tree.query(points, k=k)
        cand = self.sample_face[j]  # (N, k)
        q = closest_point_on_triangles(np.repeat(points, k, axis=0), self.corners[cand.ravel()])
        d = np.linalg.norm(q - np.repeat(points, k, axis=0), axis=1).reshape(-1, k)
        return cand[np.arange(len(points)), np.argmin(d, axis=1)]


def merged(mesh) -> tuple[np.ndarray, np.ndarray]:
    m = mesh.merged().parts[0]
    return m.vertices.astype(np.float64), m.faces


def chamfer(src: Source, mesh, samples: int, seeds: int = 1) -> float:
    """Symmetric mean surface distance, % of the source's diagonal, averaged over `seeds` sample
    sets (one set's noise is about +-2 % at 30000 samples, +-4 % on meshes matched to 1e-5)."""
    v, f = merged(mesh)
    return float(np.mean([surface_distance(src.vertices, src.faces, v, f, samples=samples, seed=10 * s)
                          ["symmetric_pct_diag"] for s in range(seeds)]))


def normal_error(src: Source, mesh, samples: int) -> tuple[float, float]:
    """(mean angle in degrees, % of samples facing like the source) at area-uniform samples."""
    v, f = merged(mesh)
    n = face_normals(v, f).astype(np.float64)
    area = np.linalg.norm(n, axis=1)
    rng = np.random.default_rng(1)
    live = np.flatnonzero(area > 0)
    cdf = np.cumsum(area[live])
    face = live[np.minimum(np.searchsorted(cdf, rng.random(samples) * cdf[-1]), len(live) - 1)]
    s, r = np.sqrt(rng.random(samples))[:, None], rng.random(samples)[:, None]
    t = v[f[face]]
    points = (1 - s) * t[:, 0] + s * (1 - r) * t[:, 1] + s * r * t[:, 2]
    cos = np.clip(np.einsum("ij,ij->i", n[face] / area[face, None], src.normals[src.closest_face(points)]), -1, 1)
    return float(np.degrees(np.arccos(cos)).mean()), float(100 * (cos > 0).mean())


def turned_faces(before, after) -> int:
    """Faces of `after` whose normal is 90 degrees or more from that of the face of `before` (the
    same part) they lie in, in texture space."""
    count = 0
    for a, b in zip(before.parts, after.parts):
        if not len(b.faces):
            continue
        tri = a.uv[a.faces].astype(np.float64)  # (F, 3, 2)
        probe = b.uv[b.faces].astype(np.float64).mean(axis=1)
        k = min(8, len(tri))
        _, cand = cKDTree(tri.mean(axis=1)).query(probe, k=k)
        cand = cand.reshape(len(probe), k)
        # Barycentric containment; the face containing the probe best (least negative weight).
        p0, e1, e2 = tri[cand, 0], tri[cand, 1] - tri[cand, 0], tri[cand, 2] - tri[cand, 0]
        rel = probe[:, None] - p0
        det = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
        det = np.where(det == 0, 1e-300, det)
        w1 = (rel[..., 0] * e2[..., 1] - rel[..., 1] * e2[..., 0]) / det
        w2 = (e1[..., 0] * rel[..., 1] - e1[..., 1] * rel[..., 0]) / det
        inside = np.minimum(np.minimum(w1, w2), 1 - w1 - w2)
        origin = cand[np.arange(len(probe)), np.argmax(inside, axis=1)]
        na = face_normals(a.vertices, a.faces).astype(np.float64)[origin]
        nb = face_normals(b.vertices, b.faces).astype(np.float64)
        # Faces without area have no direction to turn from or to (the zero-area columns count them).
        proper = (np.linalg.norm(na, axis=1) > 0) & (np.linalg.norm(nb, axis=1) > 0)
        count += int(((np.einsum("ij,ij->i", na, nb) <= 0) & proper).sum())
    return count


def gim_for(path: Path, name: str, resolution: int, work: Path | None):
    cached = work / f"{name.replace('/', '__')}.{resolution}.npz" if work else None
    if cached is not None and cached.exists():
        return load_gim(cached)
    gim = convert_mesh(path, resolution=resolution).gim
    if cached is not None:
        save_gim(gim, cached)
    return gim


def measure(name: str, src: Source, gim, args) -> tuple[list, list | None]:
    """One table row of hygiene, stitching and budget numbers; one of diagonal rules (or None)."""
    own = open_boundary_length(src.vertices, src.faces)
    plain = extract_mesh(gim, normals=False, stitch=False)
    t = time.perf_counter()
    stitched = stitch(plain)  # what extract_mesh(gim, stitch=True) does after triangulating
    t_stitch = time.perf_counter() - t
    h0, h1 = hygiene(plain), hygiene(stitched)
    b0 = open_boundary_length(*merged(plain)) - own
    b1 = open_boundary_length(*merged(stitched)) - own
    d0, d1 = chamfer(src, plain, args.samples, args.seeds), chamfer(src, stitched, args.samples, args.seeds)
    (e0, f0), (e1, f1) = normal_error(src, plain, args.samples), normal_error(src, stitched, args.samples)
    row = [name, gim.resolution[0], f"{plain.num_faces:,}",
           *(f"{h[k]}" for k in ("zero_area_faces", "unused_vertices", "non_manifold_edges") for h in (h0, h1)),
           turned_faces(plain, stitched), f"{1 - b1 / b0:.0%}" if b0 > 0 else "-",
           f"{d0:.5f}", f"{d1:.5f}", f"{d1 / d0 - 1:+.1%}" if d0 > 0 else "-",
           f"{e0:.2f} / {e1:.2f}", f"{f0:.2f} / {f1:.2f}", f"{t_stitch:.2f}"]
    if args.faces > 0:
        small = extract_mesh(gim, normals=False, stitch=True, max_faces=args.faces)
        h = hygiene(small)
        row += [f"{small.num_faces:,}", f"{chamfer(src, small, args.samples):.3f}",
                "/".join(str(h[k]) for k in ("zero_area_faces", "unused_vertices", "non_manifold_edges"))]
    rules = None
    if args.rules:
        rules = [name, gim.resolution[0]]
        for rule in DIAGONALS:
            mesh = plain if rule == DEFAULT_DIAGONAL else extract_mesh(gim, normals=False, diagonal=rule)
            rules.append((chamfer(src, mesh, args.samples), normal_error(src, mesh, args.samples)[0]))
    return row, rules


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=SHARED)
    ap.add_argument("--resolutions", default="256,512,768")
    ap.add_argument("--only", default="", help="comma-separated parts of mesh names to keep")
    ap.add_argument("--samples", type=int, default=30000)
    ap.add_argument("--seeds", type=int, default=1, help="sample sets the stitching Chamfer columns average over")
    ap.add_argument("--faces", type=int, default=5000, help="polygon budget to check (0: skip)")
    ap.add_argument("--rules", action="store_true", help="also measure every diagonal rule")
    ap.add_argument("--work", type=Path, help="cache the converted GIMs here")
    args = ap.parse_args()
    if args.work:
        args.work.mkdir(parents=True, exist_ok=True)
    only = [s for s in args.only.split(",") if s]
    rows, rule_rows = [], []
    for path in find_meshes(args.meshes):
        name = path.relative_to(args.meshes).as_posix()
        if only and not any(s in name for s in only):
            continue
        src = Source(path)
        for res in map(int, args.resolutions.split(",")):
            try:
                row, rules = measure(name, src, gim_for(path, name, res, args.work), args)
            except Exception as e:  # a row per mesh, whatever happens
                rows.append([name, res, f"error: {e}"])
                continue
            rows.append(row)
            if rules:
                rule_rows.append(rules)
            print(f"{name} {res} done", file=sys.stderr, flush=True)
    print(f"machine: {machine()}; Chamfer and normals from {args.samples} samples per surface "
          f"(stitching columns: mean of {args.seeds} sample sets)\n")
    header = ["mesh", "res", "faces", "zero-area", "stitched", "unused", "stitched", "non-manifold", "stitched",
              "turned", "crack closed", "Chamfer %", "stitched %", "stitching", "normal error deg", "facing %",
              "stitch s"]
    if args.faces > 0:
        header += [f"faces @{args.faces}", f"Chamfer % @{args.faces}", f"zero-area/unused/non-manifold @{args.faces}"]
    print(table(header, rows))
    if rule_rows:
        print(f"\nDiagonal rules, unstitched: Chamfer % / mean normal error (deg); default {DEFAULT_DIAGONAL}\n")
        cells = [[r[0], r[1], *(f"{c:.5f} / {e:.2f}" for c, e in r[2:])] for r in rule_rows]
        print(table(["mesh", "res", *DIAGONALS], cells))
        chamfers = np.array([[c for c, _ in r[2:]] for r in rule_rows])
        errors = np.array([[e for _, e in r[2:]] for r in rule_rows])
        ok = chamfers.min(axis=1) > 0  # exact boxes (Chamfer 0 for every rule) say nothing
        base = DIAGONALS.index("shorter")
        ratio = np.exp(np.log(chamfers[ok] / chamfers[ok, base:base + 1]).mean(axis=0))
        eratio = np.exp(np.log(errors[ok] / errors[ok, base:base + 1]).mean(axis=0))
        best = np.bincount(np.argmin(chamfers[ok], axis=1), minlength=len(DIAGONALS))
        print("\n" + table(["", *DIAGONALS], [["Chamfer / shorter's", *(f"{x:.3f}" for x in ratio)],
                                              ["normal error / shorter's", *(f"{x:.3f}" for x in eratio)],
                                              ["lowest Chamfer (rows)", *best.tolist()]]))


if __name__ == "__main__":
    main()
