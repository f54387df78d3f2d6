"""Charts from a mesh's own UV atlas: the locally invertible pieces of its UV mapping.

Paper section 3.3.2: the UV map rho is not invertible as a whole (islands overlap, are mirrored
or tiled, positions repeat with distinct UVs), but it is *locally* invertible, and its islands
carry meaning. Two faces belong to one chart when they share a 3D edge with the same texture
coordinates at both ends (so UV seams, where positions repeat with distinct UVs, cut charts) and
their UV triangles lie on opposite sides of that edge (so creases, where the mapping folds back
onto itself, cut charts too: the exact local-injectivity test for a piecewise-linear map, which
the paper approximates with minima of a UV-access heat map). Faces of different materials never
share a chart. Faces with no usable UVs (none, or a zero-area UV triangle) are unwrapped with
xatlas, and xatlas's layout is charted by the same rule.

Every chart is then mirrored when its UV triangles wind clockwise relative to the faces' own
(outward) winding, so that the image's counter-clockwise triangles give outward normals, and
scaled so that its area in chart units equals its 3D surface area (equal-area layout).

Islands too small for the image (pipeline.py decides which, at the layout's scale) are folded
into clusters: `island_clusters` picks those that touch another candidate chart in 3D, and
build_charts(mesh, unwrap=...) hands their faces to xatlas together, which charts each
connected cluster anew (section 3.3.2's xatlas path, as for faces without UVs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gimdiff_cli.convert.source import MIN_FACE_AREA, SourceMesh, triangle_areas_3d
from gimdiff_cli.convert.unwrap import face_uvs

# Unit-box positions are welded on a 2^-20 grid (~1e-6): exact duplicates always agree, and a
# seam's two sides are never closer than this in any real mesh.
_WELD = 2.0 ** 20
# UV triangles smaller than this (in UV units squared) carry no parameterisation: palette-style
# textures map whole faces to one texel.
MIN_UV_AREA = 1e-12
# A chart stretched by more than 4x (relative to itself) over this share of its area is split
# into bands of similar stretch.
_NONUNIFORM = 0.1
# Faces without UVs whose height is under this share of their longest edge are not handed to
# xatlas: in float32 it can neither chart nor pack them (all-sliver input comes back NaN), and at
# any image resolution they cover no pixel (1e-5 of a unit-box-long edge is 1/50 of a pixel at
# 2048 px). They count as degenerate, like zero-area faces.
SLIVER_ASPECT = 1e-5


@dataclass(frozen=True, eq=False)
class Charts:
    """Chart faces, ordered by chart.

    face: (M,) int64 index of each chart face in the SourceMesh; chart: (M,) int32 chart id 0..K-1,
    non-decreasing; coords: (M, 3, 2) float64 corner positions in chart units (counter-clockwise,
    area equal to the 3D area, origin arbitrary); hand: (K,) bool, True where the chart comes
    from the mesh's own UVs, False where xatlas made it; mirrored: (K,) bool; dropped: number of
    degenerate source faces left out; hand_area_fraction: 3D area share of hand-unwrapped faces
    (of total_area); total_area: 3D area of the non-degenerate source faces (unit-box units^2),
    including any charts that `select` left out.
    """

    face: np.ndarray
    chart: np.ndarray
    coords: np.ndarray
    hand: np.ndarray
    mirrored: np.ndarray
    dropped: int
    hand_area_fraction: float
    total_area: float

    @property
    def num_charts(self) -> int:
        return len(self.hand)

    @property
    def areas(self) -> np.ndarray:
        """(K,) float64 chart areas in chart units^2, which equal their 3D areas (equal-area charts)."""
        return np.bincount(self.chart, weights=np.abs(signed_uv_areas(self.coords)), minlength=self.num_charts)

    def select(self, keep: np.ndarray) -> Charts:
        """The charts where `keep` (K,) bool is True, renumbered 0..K'-1 in order; the others'
        faces are left out (total_area still counts them; hand_area_fraction no longer does)."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.num_charts,):
            raise ValueError(f"keep has shape {keep.shape}, want ({self.num_charts},)")
        rows = keep[self.chart]
        new_id = np.cumsum(keep) - 1
        lost_hand = float(self.areas[~keep & self.hand].sum())
        fraction = self.hand_area_fraction - (lost_hand / self.total_area if self.total_area > 0 else 0.0)
        return Charts(face=self.face[rows], chart=new_id[self.chart[rows]].astype(np.int32),
                      coords=self.coords[rows], hand=self.hand[keep], mirrored=self.mirrored[keep],
                      dropped=self.dropped, hand_area_fraction=max(fraction, 0.0), total_area=self.total_area)


def build_charts(mesh: SourceMesh, unwrap: np.ndarray | None = None) -> Charts:
    """Split `mesh` into charts (module docstring). `unwrap`: optional (F,) bool of faces to
    unwrap with xatlas even though they have UVs (charts that overlapped themselves)."""
    area3 = triangle_areas_3d(mesh.corners)
    keep = area3 > MIN_FACE_AREA
    uv_area = signed_uv_areas(mesh.uv)
    has_uv = keep & usable_uvs(uv_area)
    if unwrap is not None:
        has_uv &= ~unwrap
    pos_id = welded_corners(mesh.corners)

    hand_faces = np.flatnonzero(has_uv)
    hand_labels = _chart_labels(pos_id[hand_faces], mesh.uv[hand_faces], mesh.material[hand_faces])
    bands = _stretch_bands(hand_labels, area3[hand_faces], np.abs(uv_area[hand_faces]))
    if bands is not None:  # split strongly non-uniform charts into bands of similar stretch
        key = mesh.material[hand_faces].astype(np.int64) * 64 + bands
        hand_labels = _chart_labels(pos_id[hand_faces], mesh.uv[hand_faces], key)
    parts = [(hand_faces, hand_labels, mesh.uv[hand_faces], True)]
    sliver = _sliver_faces(mesh.corners, area3)
    keep &= has_uv | ~sliver
    auto_faces = np.flatnonzero(keep & ~has_uv)
    if len(auto_faces):
        auto_uv = _xatlas_uvs(mesh.corners[auto_faces], pos_id[auto_faces])
        # Should xatlas still answer NaN for a face (as it did for a 94-part camera's sliver trim
        # before SLIVER_ASPECT kept those out), the face counts as degenerate.
        unusable = ~np.isfinite(auto_uv).all(axis=(1, 2))
        if unusable.any():
            keep[auto_faces[unusable]] = False
            auto_faces, auto_uv = auto_faces[~unusable], auto_uv[~unusable]
    if len(auto_faces):
        auto_labels = _chart_labels(pos_id[auto_faces], auto_uv, np.zeros(len(auto_faces), np.int32))
        parts.append((auto_faces, auto_labels, auto_uv, False))

    faces, charts, coords, hand = [], [], [], []
    next_id = 0
    for face_idx, labels, uv, is_hand in parts:
        if len(face_idx) == 0:
            continue
        faces.append(face_idx)
        charts.append(labels + next_id)
        coords.append(uv)
        n = int(labels.max()) + 1
        hand.append(np.full(n, is_hand))
        next_id += n
    if not faces:  # nothing with area survived: the caller says so (pipeline: "no face has a non-zero area")
        faces, charts, coords, hand = [np.zeros(0, np.int64)], [np.zeros(0, np.int32)], [np.zeros((0, 3, 2))], [np.zeros(0, bool)]
    face = np.concatenate(faces)
    chart = np.concatenate(charts).astype(np.int32)
    order = np.argsort(chart, kind="stable")
    face, chart = face[order], chart[order]
    coords, mirrored = _orient_and_scale(np.concatenate(coords)[order], chart, area3[face], next_id)
    total = area3[keep].sum()
    return Charts(
        face=face, chart=chart, coords=coords, hand=np.concatenate(hand), mirrored=mirrored,
        dropped=int((~keep).sum()),
        hand_area_fraction=float(area3[has_uv].sum() / total) if total > 0 else 0.0,
        total_area=float(total),
    )


def island_clusters(mesh: SourceMesh, charts: Charts, small: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clusters of small hand-made islands that xatlas may fold into fewer, larger charts.

    small: (K,) bool. Candidates are the small hand-made charts and every xatlas chart (clusters
    made before, faces without UVs); candidates that share a welded 3D vertex are connected. A
    small island is mergeable when its cluster (connected component) holds at least one other
    chart: unwrapping the cluster as one piece can then make fewer charts. A small island that
    touches only large hand-made islands, or nothing (a separate little part), is left alone:
    xatlas would give it back as one chart again, and large islands keep their own UVs. What
    counts as small is the caller's choice (pipeline.py: under a pixel and its ring).
    Returns (cluster: (K,) int64 cluster id of every candidate, -1 for the others;
    merge: (K,) bool, the mergeable small islands).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    small = np.asarray(small, dtype=bool) & charts.hand
    cluster = np.full(charts.num_charts, -1, np.int64)
    if not small.any():
        return cluster, small
    candidate = small | ~charts.hand
    rows = np.flatnonzero(candidate[charts.chart])
    # Faces 0..n-1 and welded vertices n..n+V-1 as one bipartite graph: faces sharing a vertex
    # end up in one component without forming the (much larger) face-face adjacency.
    _, vertex = np.unique(welded_corners(mesh.corners[charts.face[rows]]), return_inverse=True)
    n = len(rows)
    graph = coo_matrix((np.ones(3 * n), (np.repeat(np.arange(n), 3), n + vertex.ravel())),
                       shape=(n + int(vertex.max()) + 1,) * 2)
    _, component = connected_components(graph, directed=False)
    # A chart is connected through its own shared edges, so all its faces share one component.
    cluster[charts.chart[rows]] = component[:n]
    members = np.bincount(cluster[candidate], minlength=int(component.max()) + 1)
    return cluster, small & (members[np.maximum(cluster, 0)] >= 2)


def welded_corners(corners: np.ndarray) -> np.ndarray:
    """(F, 3, 3) unit-box corner positions -> (F, 3) int64 ids, equal for corners at one place."""
    return _weld(corners.reshape(-1, 3), _WELD).reshape(-1, 3)


def usable_uvs(uv_area: np.ndarray) -> np.ndarray:
    """(F,) signed UV areas -> (F,) bool: the faces whose UVs can place them (finite, not of zero
    area); the others are unwrapped with xatlas."""
    return np.isfinite(uv_area) & (np.abs(uv_area) > MIN_UV_AREA)


def signed_uv_areas(uv: np.ndarray) -> np.ndarray:
    """(F, 3, 2) -> (F,) signed areas, positive for counter-clockwise (u right, v up); NaN stays NaN."""
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _weld(points: np.ndarray, grid: float) -> np.ndarray:
    """(N, D) -> (N,) int64 ids, equal for points that fall in the same grid cell."""
    q = np.round(points * grid).astype(np.int64)
    q -= q.min(axis=0)
    bits = max(int(q.max()).bit_length(), 1)
    if bits * q.shape[1] <= 63:  # pack the cell into one int64: a 1D unique is ~10x faster
        key = np.zeros(len(q), np.int64)
        for k in range(q.shape[1]):
            key = (key << bits) | q[:, k]
        _, ids = np.unique(key, return_inverse=True)
    else:
        _, ids = np.unique(q, axis=0, return_inverse=True)
    return ids.ravel()


def _chart_labels(pos_id: np.ndarray, uv: np.ndarray, material: np.ndarray) -> np.ndarray:
    """Connected components of faces under the chart rule. pos_id: (F, 3) welded corner ids,
    uv: (F, 3, 2), material: (F,) -> (F,) labels 0..K-1."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(pos_id)
    if n == 0:
        return np.zeros(0, np.int64)
    uv_id = _weld(uv.reshape(-1, 2), 2.0 ** 24).reshape(-1, 3)
    k0 = np.array([0, 1, 2])
    k1 = np.array([1, 2, 0])
    p0, p1 = pos_id[:, k0].ravel(), pos_id[:, k1].ravel()
    t0, t1 = uv_id[:, k0].ravel(), uv_id[:, k1].ravel()
    swap = p0 > p1
    lo_p, hi_p = np.where(swap, p1, p0), np.where(swap, p0, p1)
    lo_t, hi_t = np.where(swap, t1, t0), np.where(swap, t0, t1)
    mat = np.repeat(material, 3)
    face = np.repeat(np.arange(n), 3)
    edge = np.tile(np.arange(3), n)
    # Ids are < 3n, so (lo, hi) positions and (lo, hi) UVs each pack into one int64.
    pos_key = lo_p * (3 * n) + hi_p
    uv_key = lo_t * (3 * n) + hi_t
    order = np.lexsort((uv_key, pos_key, mat))
    key = np.stack([mat, pos_key, uv_key], axis=1)[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    # An edge joins two faces only when exactly two edges carry its key (three or more is a
    # non-manifold fan, which no chart can hold injectively).
    starts = np.flatnonzero(np.concatenate([[True], ~same]))
    counts = np.diff(np.concatenate([starts, [len(order)]]))
    pair = starts[counts == 2]
    fa, fb = face[order[pair]], face[order[pair + 1]]
    ea, eb = edge[order[pair]], edge[order[pair + 1]]
    # Opposite sides: the third corners' orientations about the shared UV edge differ in sign.
    a_uv, b_uv = uv[fa, ea], uv[fa, (ea + 1) % 3]
    side_a = _orient(a_uv, b_uv, uv[fa, (ea + 2) % 3])
    side_b = _orient(a_uv, b_uv, uv[fb, (eb + 2) % 3])
    ok = side_a * side_b < 0
    adj = coo_matrix((np.ones(int(ok.sum())), (fa[ok], fb[ok])), shape=(n, n))
    _, labels = connected_components(adj, directed=False)
    return labels.astype(np.int64)


def _stretch_bands(labels: np.ndarray, area3: np.ndarray, area_uv: np.ndarray) -> np.ndarray | None:
    """Octave bands of each face's linear stretch relative to its chart, for charts that need them.

    Equal-area scaling fixes a chart's total area, but a UV map whose density varies a lot (a
    head projected onto one disc) still starves its compressed region of pixels: surface there
    is lost. Such charts are cut where the stretch crosses a power of two, so that every piece
    can get its own equal-area scale and no region is sampled more than 2x coarser than another
    of its piece. A chart counts as non-uniform when over `_NONUNIFORM` of its area is stretched
    by more than 4x either way relative to the chart (milder variation costs less than the
    seams that splitting adds). Returns (F,) int64 bands in [0, 64), or None when no chart needs it.
    """
    n = int(labels.max()) + 1 if len(labels) else 0
    if n == 0:
        return None
    density = area3 / np.maximum(area_uv, 1e-300)  # 3D area per UV area, face by face
    chart_density = np.bincount(labels, weights=area3, minlength=n) / np.maximum(
        np.bincount(labels, weights=area_uv, minlength=n), 1e-300)
    rel = np.log2(np.maximum(density / chart_density[labels], 1e-30)) / 2.0  # log2 linear stretch
    off = np.abs(rel) > 2.0
    chart_area = np.bincount(labels, weights=area3, minlength=n)
    bad = np.bincount(labels, weights=area3 * off, minlength=n) > _NONUNIFORM * chart_area
    if not bad.any():
        return None
    band = np.clip(np.floor(rel + 0.5), -31, 31).astype(np.int64) + 32
    return np.where(bad[labels], band, 32)


def _orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Twice the signed area of the triangles (a, b, c), all (N, 2)."""
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _orient_and_scale(uv: np.ndarray, chart: np.ndarray, area3: np.ndarray, num_charts: int):
    """Mirror clockwise charts (u -> -u) and scale each to equal area; chart is sorted."""
    signed = signed_uv_areas(uv)
    total_signed = np.bincount(chart, weights=signed, minlength=num_charts)
    mirrored = total_signed < 0
    coords = uv.copy()
    coords[mirrored[chart], :, 0] *= -1.0
    uv_area = np.bincount(chart, weights=np.abs(signed), minlength=num_charts)
    a3 = np.bincount(chart, weights=area3, minlength=num_charts)
    scale = np.sqrt(a3 / np.maximum(uv_area, 1e-300))
    coords *= scale[chart][:, None, None]
    return coords, mirrored


def _sliver_faces(corners: np.ndarray, area3: np.ndarray) -> np.ndarray:
    """(F,) bool: faces (F, 3, 3) whose height over their longest edge is under SLIVER_ASPECT
    (area3: (F,) their 3D areas)."""
    longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
    return 2.0 * area3 < SLIVER_ASPECT * longest ** 2


def _xatlas_uvs(corners: np.ndarray, pos_id: np.ndarray) -> np.ndarray:
    """Unwrap faces (F, 3, 3) with xatlas over their welded connectivity -> (F, 3, 2) UVs
    (unwrap.py: in a child process, cut into pieces should xatlas crash)."""
    ids, inverse = np.unique(pos_id.ravel(), return_inverse=True)
    vertices = np.zeros((len(ids), 3), np.float32)
    vertices[inverse] = corners.reshape(-1, 3)
    return face_uvs(vertices, inverse.reshape(-1, 3).astype(np.uint32))
