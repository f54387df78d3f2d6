"""Shape metrics for generated objects: set-to-set generative metrics and mesh statistics.

numpy + scipy only (no torch, no trimesh). Distances are in normalised units: a shape is first
centred on its bounding-box centre and scaled so that its longest bounding-box side is 1.

| function                 | input                                    | output                                  |
|--------------------------|------------------------------------------|-----------------------------------------|
| `sample_surface`         | vertices (V, 3), faces (F, 3), n, seed   | (n, 3) area-uniform surface points      |
| `normalise_points`       | (N, 3)                                   | (N, 3), bbox centre 0, longest side 1   |
| `chamfer`                | (N, 3), (M, 3)                           | float, squared distances (PointFlow)    |
| `chamfer_matrix`         | clouds A (a), clouds B (b)               | (a, b) float64                          |
| `mmd`, `coverage`, `one_nna` | Chamfer matrices                     | float (MMD in squared units; COV and 1-NNA as fractions) |
| `weld`                   | vertices (V, 3), faces (F, 3)            | faces (F, 3) on welded vertex ids       |
| `speck_share`, `long_face_share`, `mean_face_angle` | a normalised face soup | float             |
| `detached_share`         | (N, 3) surface samples                   | float, share of points apart from the largest piece |
| `mask_components`        | (H, W) bool                              | int                                     |
| `neighbour_spacing`      | xyz (H, W, 3), mask, chart               | float                                   |
| `pixel_areas`            | xyz (H, W, 3), mask, chart               | (H, W) 3D area each pixel stands for    |

The generative metrics follow PointFlow (Yang et al. 2019) and LION (Zeng et al. 2022): with
samples S and references R, MMD = mean over r of min over s of CD(s, r); COV = share of
references that are the nearest reference of at least one sample; 1-NNA = the accuracy of the
leave-one-out 1-nearest-neighbour classifier over S u R (50 % when the sets are alike and
independent; 100 % when every shape's nearest neighbour is from its own set; below 50 % when
samples sit on top of references, a memorising model: exact copies read 0 %).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

# -- point clouds -------------------------------------------------------------------------------


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """vertices (V, 3) float, faces (F, 3) int -> (F,) float64 triangle areas (units of vertices squared)."""
    t = np.asarray(vertices, np.float64)[faces]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 points uniform by area on the triangles (vertices (V, 3), faces (F, 3)),
    drawn from `np.random.default_rng(seed)`. Raises ValueError when the surface has no area."""
    area = face_areas(vertices, faces)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError(f"cannot sample a surface of area {total} ({len(faces)} faces)")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(faces), n, p=area / total)
    u, v = rng.random((2, n))
    flip = u + v > 1  # fold the unit square onto the triangle: uniform barycentrics
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    t = np.asarray(vertices, np.float64)[faces[pick]]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def normalisation(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(N, 3) -> (bounding-box centre (3,), 1 / longest side): normalised = (p - centre) * scale."""
    p = np.asarray(points, np.float64)
    lo, hi = p.min(0), p.max(0)
    return (lo + hi) / 2, 1.0 / max(float((hi - lo).max()), 1e-12)


def normalise_points(points: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3) float64 with the bounding-box centre at the origin and the longest side 1."""
    centre, scale = normalisation(points)
    return (np.asarray(points, np.float64) - centre) * scale


def chamfer(x: np.ndarray, y: np.ndarray, tree_x: cKDTree | None = None, tree_y: cKDTree | None = None) -> float:
    """Chamfer distance of point sets x (N, 3) and y (M, 3), PointFlow's convention: squared
    Euclidean distances, a mean per direction, the two directions summed (not averaged):
    CD = mean_x min_y |x - y|^2 + mean_y min_x |x - y|^2. Symmetric, 0 for identical sets.
    Prebuilt trees of x and y may be passed to save their construction."""
    tree_x = tree_x or cKDTree(x)
    tree_y = tree_y or cKDTree(y)
    dxy = tree_y.query(x)[0]
    dyx = tree_x.query(y)[0]
    return float(np.mean(dxy ** 2) + np.mean(dyx ** 2))


def chamfer_matrix(a: Sequence[np.ndarray], b: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Chamfer distances (`chamfer`) of every cloud of `a` (each (N_i, 3)) to every cloud of `b`:
    (len(a), len(b)) float64. With `b` None, the symmetric matrix of `a` to itself (0 diagonal)."""
    ta = [cKDTree(p) for p in a]
    if b is None:
        out = np.zeros((len(a), len(a)))
        for i in range(len(a)):
            for j in range(i + 1, len(a)):
                out[i, j] = out[j, i] = chamfer(a[i], a[j], ta[i], ta[j])
        return out
    tb = [cKDTree(p) for p in b]
    return np.array([[chamfer(x, y, tx, ty) for y, ty in zip(b, tb)] for x, tx in zip(a, ta)]).reshape(len(a), len(b))


# -- set-to-set metrics -------------------------------------------------------------------------


def mmd(d_sr: np.ndarray) -> float:
    """Minimum matching distance: d_sr (n samples, m references) -> mean over references of the
    distance to their nearest sample (the units of d_sr: squared normalised units for Chamfer)."""
    return float(np.min(d_sr, axis=0).mean())


def coverage(d_sr: np.ndarray) -> float:
    """d_sr (n, m) -> the fraction (0..1) of the m references that are the nearest reference of at
    least one sample (ties: the first reference)."""
    return len(np.unique(np.argmin(d_sr, axis=1))) / d_sr.shape[1]


def one_nna(d_ss: np.ndarray, d_rr: np.ndarray, d_sr: np.ndarray) -> float:
    """Leave-one-out 1-nearest-neighbour accuracy (0..1) over S u R, labels 'sample' and
    'reference': d_ss (n, n), d_rr (m, m), d_sr (n, m) distances. Each shape is classified by its
    nearest other shape (ties: the first in the order S then R); 0.5 is ideal."""
    n, m = d_sr.shape
    full = np.block([[d_ss, d_sr], [d_sr.T, d_rr]]).astype(np.float64)
    np.fill_diagonal(full, np.inf)
    label = np.r_[np.zeros(n, bool), np.ones(m, bool)]
    return float(np.mean(label[np.argmin(full, axis=1)] == label))


def spread(d_ss: np.ndarray, d_rr: np.ndarray) -> float:
    """Diversity of the samples relative to the references: mean distance between two different
    samples over mean distance between two different references (d_ss (n, n), d_rr (m, m), n, m
    >= 2). 1 is the references' own variety; a model that collapses onto a few shapes scores
    near 0, one that scatters (noise, broken parts) above 1. COV and 1-NNA mix this with
    fidelity; the ratio tells the two apart."""
    def mean_off_diagonal(d: np.ndarray) -> float:
        n = len(d)
        if n < 2:
            raise ValueError("spread needs at least two shapes in each set")
        return float((d.sum() - np.trace(d)) / (n * (n - 1)))

    return mean_off_diagonal(d_ss) / mean_off_diagonal(d_rr)


def set_metrics(samples: Sequence[np.ndarray], references: Sequence[np.ndarray],
                d_rr: np.ndarray | None = None) -> dict[str, float]:
    """Point clouds of samples and references -> {"1-NNA", "COV", "MMD", "spread"} (fractions,
    Chamfer, the ratio of `spread`; spread is NaN with fewer than two of either). `d_rr`, the
    references' own `chamfer_matrix` when already known: several sets scored against one
    reference set need it once."""
    d_sr, d_ss = chamfer_matrix(samples, references), chamfer_matrix(samples)
    d_rr = chamfer_matrix(references) if d_rr is None else d_rr
    ratio = spread(d_ss, d_rr) if min(len(d_ss), len(d_rr)) >= 2 else float("nan")
    return {"1-NNA": one_nna(d_ss, d_rr, d_sr), "COV": coverage(d_sr), "MMD": mmd(d_sr), "spread": ratio}


# -- mesh statistics (on a normalised face soup) ------------------------------------------------


def normalise_mesh(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) -> (V, 3) float64 scaled as `normalise_points` over the vertices the faces use."""
    v = np.asarray(vertices, np.float64)
    used = np.unique(faces) if len(faces) else np.arange(len(v))
    if not len(used):
        return v
    centre, scale = normalisation(v[used])
    return (v - centre) * scale


def weld(vertices: np.ndarray, faces: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """faces (F, 3) re-indexed so that vertices (V, 3) within about `tol` (the same cell of a
    `tol` grid) share one id: seams stitched to the same position and crease-split copies join."""
    if not len(vertices):
        return np.asarray(faces, np.int64)
    key = np.round(np.asarray(vertices, np.float64) / tol).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    return inverse.reshape(-1)[faces]


def face_components(faces: np.ndarray) -> np.ndarray:
    """faces (F, 3) on welded ids -> (F,) int component id: faces sharing a vertex are connected."""
    f = len(faces)
    if not f:
        return np.zeros(0, np.int64)
    v = int(faces.max()) + 1
    rows = np.repeat(np.arange(f), 3)
    graph = sparse.coo_matrix((np.ones(3 * f), (rows, f + faces.reshape(-1))), shape=(f + v, f + v))
    return connected_components(graph, directed=False)[1][:f]


def speck_share(vertices: np.ndarray, faces: np.ndarray, threshold: float = 0.01, tol: float = 1e-6) -> float:
    """Share (0..1) of the surface area in connected pieces (faces joined through welded shared
    vertices, over the whole object) whose area is under `threshold` of the object's area:
    stray shards. vertices (V, 3), faces (F, 3); NaN for a surface without area."""
    area = face_areas(vertices, faces)
    total = area.sum()
    if total <= 0:
        return float("nan")
    comp = face_components(weld(vertices, faces, tol))
    per = np.bincount(comp, weights=area)
    return float(per[per < threshold * total].sum() / total)


def detached_share(points: np.ndarray, gap: float = 3.0, min_piece: float = 0.01) -> float:
    """Share (0..1) of a surface's sample points that lie in pieces apart from its largest one: a
    lamp shade floating over its pole, a trunk under (not in) its crown. Pieces are the clusters of
    points linked when closer than `gap` times the cloud's median nearest-neighbour distance (the
    sampling's own scale, so any density works); pieces of under `min_piece` of the points are
    not counted (random sampling leaves stray points on sparse stretches). points: (N, 3) area-
    uniform samples (`sample_surface`), N >= 2. Unlike `speck_share`, which follows mesh
    connectivity, this sees gaps in space: two charts that touch count as one piece."""
    points = np.asarray(points, np.float64)
    if len(points) < 2:
        raise ValueError(f"detached_share needs at least 2 points, got {len(points)}")
    tree = cKDTree(points)
    nearest = tree.query(points, k=2)[0][:, 1]
    radius = gap * float(np.median(nearest))
    if radius <= 0:  # more than half the points coincide: one piece
        return 0.0
    pairs = tree.query_pairs(radius, output_type="ndarray")
    n = len(points)
    graph = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    sizes = np.bincount(connected_components(graph, directed=False)[1])
    counted = sizes[sizes >= min_piece * n]
    return float((counted.sum() - counted.max()) / n) if len(counted) else 0.0


def long_face_share(vertices: np.ndarray, faces: np.ndarray, max_edge: float = 0.1) -> float:
    """Share (0..1) of the area in faces with an edge longer than `max_edge` (in the vertices'
    units: 0.1 of the longest side once normalised): faces stretched across space. NaN without area."""
    area = face_areas(vertices, faces)
    total = area.sum()
    if total <= 0:
        return float("nan")
    t = np.asarray(vertices, np.float64)[faces]
    edge = np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2).max(1)
    return float(area[edge > max_edge].sum() / total)


def mean_face_angle(vertices: np.ndarray, faces: np.ndarray, part: np.ndarray | None = None,
                    tol: float = 1e-6) -> float:
    """Mean angle in degrees (0..180) between the unit normals of two faces that share an edge
    (welded vertices) within one part (`part` (F,) ids; None: one part): 0 on a flat sheet,
    the fold angle across a fold, large on crumpled surfaces. Only edges with exactly two faces of
    non-zero area count. NaN when there is no such edge."""
    faces = np.asarray(faces)
    if not len(faces):
        return float("nan")
    part = np.zeros(len(faces), np.int64) if part is None else np.asarray(part, np.int64)
    t = np.asarray(vertices, np.float64)[faces]
    normal = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    length = np.linalg.norm(normal, axis=1)
    good = length > 0
    normal = normal / np.maximum(length, 1e-300)[:, None]
    w = weld(vertices, faces, tol)
    edges = np.sort(np.stack([w, np.roll(w, -1, axis=1)], -1).reshape(-1, 2), axis=1)  # (3F, 2)
    owner = np.repeat(np.arange(len(faces)), 3)
    keep = good[owner] & (edges[:, 0] != edges[:, 1])
    key = np.column_stack([part[owner], edges])[keep]
    owner = owner[keep]
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    two = counts[inverse] == 2
    if not two.any():
        return float("nan")
    order = np.argsort(inverse[two], kind="stable")
    pairs = owner[two][order].reshape(-1, 2)  # both faces of each two-face edge, side by side
    cos = np.clip(np.einsum("ij,ij->i", normal[pairs[:, 0]], normal[pairs[:, 1]]), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).mean())


def mesh_statistics(vertices: np.ndarray, faces: np.ndarray, part: np.ndarray | None = None,
                    speck: float = 0.01, max_edge: float = 0.1) -> dict[str, float]:
    """A face soup (vertices (V, 3), faces (F, 3), part (F,)) normalised (`normalise_mesh`) ->
    {"speck", "long", "angle"}: `speck_share`, `long_face_share` (fractions), `mean_face_angle` (degrees)."""
    v = normalise_mesh(vertices, faces)
    return {"speck": speck_share(v, faces, speck), "long": long_face_share(v, faces, max_edge),
            "angle": mean_face_angle(v, faces, part)}


# -- geometry images ----------------------------------------------------------------------------


def mask_components(mask: np.ndarray) -> int:
    """(H, W) bool -> the number of 4-connected components (as mesh.parts.label_mask_components)."""
    return int(ndimage.label(np.asarray(mask, bool))[1])


def neighbour_spacing(xyz: np.ndarray, mask: np.ndarray, chart: np.ndarray) -> float:
    """Median 3D distance between 4-neighbour pixels of one chart: xyz (H, W, 3), mask (H, W)
    bool, chart (H, W) int -> float in xyz's units (NaN when no two such pixels touch)."""
    from gimdiff_cli.mesh.spacing import neighbour_distances  # numpy only

    d, _ = neighbour_distances(np.asarray(xyz, np.float64), np.where(np.asarray(mask, bool), chart, -1))
    return float(np.median(d)) if len(d) else float("nan")


def pixel_areas(xyz: np.ndarray, mask: np.ndarray, chart: np.ndarray) -> np.ndarray:
    """(H, W, 3) object-space positions, (H, W) mask and chart ids -> (H, W) float64: the 3D area a
    pixel stands for, |dP/du x dP/dv| with central differences within its chart (one-sided at a
    chart's border, 0 for a pixel with no same-chart neighbour along an axis and off the mask)."""
    p = np.asarray(xyz, np.float64)
    chart = np.asarray(chart)
    same = np.asarray(mask, bool) & (chart >= 0)

    def derivative(axis: int) -> np.ndarray:
        n = p.shape[axis]
        fwd, bwd = np.zeros_like(p), np.zeros_like(p)
        has_f, has_b = np.zeros(same.shape, bool), np.zeros(same.shape, bool)
        head, tail = [slice(None)] * 2, [slice(None)] * 2
        head[axis], tail[axis] = slice(0, n - 1), slice(1, n)
        head, tail = tuple(head), tuple(tail)
        link = same[head] & same[tail] & (chart[head] == chart[tail])  # pixel i and i + 1 on one chart
        step = p[tail] - p[head]
        fwd[head], has_f[head] = np.where(link[..., None], step, 0), link
        bwd[tail], has_b[tail] = np.where(link[..., None], step, 0), link
        count = has_f.astype(np.float64) + has_b
        return (fwd + bwd) / np.maximum(count, 1)[..., None]

    return np.where(same, np.linalg.norm(np.cross(derivative(0), derivative(1)), axis=-1), 0.0)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union (0..1) of two (H, W) bool masks (1 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
