"""Multi-chart geometry image -> triangle mesh parts (Sander et al. 2003; paper section 3.3.4).

Every valid pixel is a vertex. Each 2x2 block of pixels

    a b        a = (i, j)      b = (i, j + 1)
    c d        c = (i + 1, j)  d = (i + 1, j + 1)

gives, when all four are valid and of one chart, two triangles split along the shorter 3D
diagonal (a-d on a tie); when exactly three valid pixels of one chart remain (the fourth invalid
or of another chart), the one triangle they form; otherwise none. Blocks never wrap around the
image border. Triangles are counter-clockwise in texture space (u right, v up), so a chart whose
texture-space winding faces outwards (as `gimdiff convert` stores every chart) gets outward normals.

The four possible triangles of a block are exactly the two of each diagonal split,

    (a, c, d), (a, d, b)   split on a-d      (a, c, b), (b, c, d)   split on b-c

so each is emitted where its three corners agree on a chart and either the fourth corner does
not (the 3-valid cases) or all four agree and its diagonal is the shorter one.

The jump guard (`max_edge_ratio` k > 0) then drops every triangle with an edge longer than k times
its chart's reference spacing: the median 3D distance between 4-neighbour pixels of the chart, or
of the whole object where that is larger (a squeezed sliver chart has a tiny median of its own).
A generated GIM's pixels can jump across space inside one chart, and the faces across such a jump
span parts. docs/mesh.md has the measurements behind the default k = 16.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.mesh.parts import MeshPart, MeshParts, label_mask_components
from gimdiff_cli.mesh.texture import bleed_texture


# Real converted meshes (../shared/meshes at 256 and 512 px) have faces up to 16.4 reference
# spacings long (spot's stretched islands): 16 drops 1 face of 3.7M over 18 GIMs (docs/mesh.md).
DEFAULT_MAX_EDGE_RATIO = 16.0


def triangulate_gim(
    xyz: np.ndarray, mask: np.ndarray, chart: np.ndarray | None = None, max_edge_ratio: float = 0.0
) -> tuple[list[MeshPart], np.ndarray]:
    """Triangulate a GIM into one part per chart.

    xyz: (H, W, 3) float32 positions; mask: (H, W) bool; chart: (H, W) int ids >= 0 inside the
    mask (-1 outside), or None to use the 4-connected components of the mask. max_edge_ratio:
    the jump guard's k (module docstring; 0 = off, the plain Sander triangulation; extract_mesh
    turns it on). Every valid pixel of a chart that keeps a triangle stays a vertex, even where
    the guard took all of its own triangles (as lone pixels are kept).
    Returns (parts, pixel_of_vertex): parts in increasing chart id, named part_000, ...; charts
    that yield no triangle are left out (their pixels cannot form a surface). pixel_of_vertex is
    (sum V,) int64, the flat pixel index (i * W + j) of every vertex, parts concatenated in order.
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    labels = label_mask_components(mask) if chart is None else np.where(mask, chart, -1)
    labels, num_labels = _compact_labels(labels)
    if h < 2 or w < 2 or num_labels == 0:
        return [], np.zeros(0, np.int64)

    # Blocks are indexed by the flat pixel index p of their corner a, so b = p + 1, c = p + w and
    # d = p + w + 1 are plain shifted views; the last column has no block (no wrapping), so the
    # last pixel of row h - 2 is not a block and n stops just before it.
    flat = labels.ravel()
    n = (h - 1) * w - 1
    a, b, c, d = flat[:n], flat[1:n + 1], flat[w:w + n], flat[w + 1:w + 1 + n]
    has_block = np.ones((h - 1, w), bool)
    has_block[:, -1] = False
    has_block = has_block.ravel()[:n]
    a_ok, b_ok = has_block & (a >= 0), has_block & (b >= 0)
    ab, ac, ad = a == b, a == c, a == d
    acd = a_ok & ac & ad
    all4 = acd & ab
    ad_short = _squared_diagonal(xyz, w, n, 0, w + 1) <= _squared_diagonal(xyz, w, n, 1, w)
    split_ad, split_bc = all4 & ad_short, all4 & ~ad_short
    offset = {"a": 0, "b": 1, "c": w, "d": w + 1}
    emit = {  # triangle corners -> blocks that emit it
        "acd": (acd & ~ab) | split_ad,
        "adb": (a_ok & ad & ab & ~ac) | split_ad,
        "acb": (a_ok & ac & ab & ~ad) | split_bc,
        "bcd": (b_ok & (b == c) & (b == d) & ~ab) | split_bc,
    }
    blocks = [np.flatnonzero(where).astype(np.int32) for where in emit.values()]
    faces_px = np.empty((sum(map(len, blocks)), 3), np.int32)
    face_label = np.empty(len(faces_px), np.int32)
    start = 0
    for corners, p0 in zip(emit, blocks):
        rows = slice(start, start + len(p0))
        for k, corner in enumerate(corners):
            faces_px[rows, k] = p0 + offset[corner]
        face_label[rows] = np.take(flat, p0 + offset[corners[0]])
        start += len(p0)
    if max_edge_ratio > 0 and len(faces_px):
        keep = _short_faces(xyz, labels, num_labels, faces_px, face_label, max_edge_ratio)
        faces_px, face_label = faces_px[keep], face_label[keep]
    return _split_parts(xyz, labels, num_labels, faces_px, face_label)


def _squared_diagonal(xyz: np.ndarray, w: int, n: int, i: int, j: int) -> np.ndarray:
    """(n,) squared 3D distance between pixels p + i and p + j for the block corners p < n."""
    p = xyz.reshape(-1, 3)
    out = np.zeros(n, np.float32)
    for k in range(3):
        e = p[i:i + n, k] - p[j:j + n, k]
        out += e * e
    return out


def neighbour_distances(xyz: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 3D distance between every pair of 4-neighbour pixels of one chart: xyz (H, W, 3),
    labels (H, W) int (>= 0 inside a chart, -1 outside) -> (distances (N,) float32, label (N,))."""
    dist, lab = [], []
    for a, b, pa, pb in ((labels[:, 1:], labels[:, :-1], xyz[:, 1:], xyz[:, :-1]),
                         (labels[1:], labels[:-1], xyz[1:], xyz[:-1])):
        same = (a == b) & (a >= 0)
        dist.append(np.linalg.norm(pa[same] - pb[same], axis=-1))
        lab.append(a[same])
    return np.concatenate(dist).astype(np.float32), np.concatenate(lab)


def reference_spacing(xyz: np.ndarray, labels: np.ndarray, num_labels: int) -> np.ndarray:
    """(K,) float32 per compact label 0..K-1: the median 3D distance between 4-neighbour pixels of
    that chart, or of the whole object where that is larger (0 for a chart without neighbours)."""
    dist, lab = neighbour_distances(xyz, labels)
    out = np.zeros(num_labels, np.float32)
    if not len(dist):
        return out
    order = np.lexsort((dist, lab))
    count = np.bincount(lab, minlength=num_labels)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    has = count > 0
    lo, hi = start + (count - 1) // 2, start + count // 2  # the two middle ranks (equal when odd)
    out[has] = 0.5 * (dist[order[lo[has]]] + dist[order[hi[has]]])
    return np.maximum(out, np.float32(np.median(dist)))


def _short_faces(xyz, labels, num_labels, faces_px, face_label, ratio):
    """(F,) bool: the faces whose longest edge is at most `ratio` times their chart's spacing."""
    limit = np.square(np.float32(ratio) * reference_spacing(xyz, labels, num_labels))[face_label]
    p = xyz.reshape(-1, 3)
    longest = np.zeros(len(faces_px), np.float32)
    for k in range(3):
        e = np.take(p, faces_px[:, k], axis=0) - np.take(p, faces_px[:, (k + 1) % 3], axis=0)
        longest = np.maximum(longest, np.einsum("ij,ij->i", e, e))
    return longest <= limit


def _split_parts(xyz, labels, num_labels, faces_px, face_label):
    """Group vertices (valid pixels) and faces by label; renumber faces into each part."""
    h, w = labels.shape
    flat = labels.ravel()
    pix = np.flatnonzero(flat >= 0).astype(np.int32)
    if num_labels == 1:  # the common single-chart case needs no sorting
        vorder, forder = pix, None
    else:
        key = np.int16 if num_labels < 2**15 else np.int32  # int16 sorts by radix: O(n)
        vorder = np.take(pix, np.argsort(np.take(flat, pix).astype(key), kind="stable"))
        forder = np.argsort(face_label.astype(key), kind="stable")
    vcount = np.bincount(flat[vorder], minlength=num_labels)
    vstart = np.concatenate([[0], np.cumsum(vcount)])
    local = np.empty(h * w, np.int32)
    local[vorder] = np.arange(len(vorder), dtype=np.int32) - np.repeat(vstart[:-1], vcount).astype(np.int32)
    faces_local = np.take(local, faces_px)  # np.take: several times faster than fancy indexing
    if forder is not None:
        faces_local = np.take(faces_local, forder, axis=0)
    fcount = np.bincount(face_label, minlength=num_labels)
    fstart = np.concatenate([[0], np.cumsum(fcount)])

    rows, cols = np.divmod(vorder, w)
    uv_all = np.empty((len(vorder), 2), np.float32)
    uv_all[:, 0] = (cols + np.float32(0.5)) / np.float32(w)
    uv_all[:, 1] = 1 - (rows + np.float32(0.5)) / np.float32(h)
    xyz_all = np.take(xyz.reshape(-1, 3), vorder, axis=0)
    parts, keep = [], []
    for lab in np.flatnonzero(fcount):
        vs, ve = vstart[lab], vstart[lab + 1]
        parts.append(MeshPart(
            name=f"part_{len(parts):03d}",
            vertices=xyz_all[vs:ve],
            faces=faces_local[fstart[lab]:fstart[lab + 1]],
            uv=uv_all[vs:ve],
            chart_id=int(lab),
        ))
        keep.append(vorder[vs:ve])
    return parts, (np.concatenate(keep).astype(np.int64) if keep else np.zeros(0, np.int64))


def _compact_labels(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Map the ids >= 0 in `labels` onto int32 0..K-1 in increasing order (-1 stays -1)."""
    labels = labels.astype(np.int64, copy=False)
    valid = labels >= 0
    if not valid.any():
        return labels, 0
    top = int(labels.max())
    if top < 4 * labels.size:  # a lookup table is O(n); np.unique would sort
        present = np.zeros(top + 2, bool)
        present[labels[valid]] = True
        table = (np.cumsum(present) - 1).astype(np.int32)
        table[-1] = -1  # index -1 (invalid pixels) reads the last entry
        return table[labels], int(present.sum())
    ids, inv = np.unique(labels[valid], return_inverse=True)
    out = np.full(labels.shape, -1, np.int32)
    out[valid] = inv
    return out, len(ids)


def extract_mesh(gim, merge_parts: bool = False, normals: bool = True, stitch: bool = False,
                 crease_angle: float | None = None, max_faces: int | None = None, smooth: int = 0,
                 max_edge_ratio: float = DEFAULT_MAX_EDGE_RATIO) -> MeshParts:
    """A GeometryImage -> its textured mesh: one part per chart (or one merged part), UVs at pixel
    centres, the albedo bled into the background so that filtering never samples it, smooth
    vertex normals unless `normals` is False (hard edges split off beyond `crease_angle` degrees),
    chart seams zippered when `stitch` is True (mesh/stitch.py; the commands do both by default),
    and at most `max_faces` faces when given (mesh/decimate.py). `smooth` > 0 first smooths the
    positions within each chart for that many iterations (mesh/smooth.py); `max_edge_ratio` is
    the jump guard (triangulate_gim; 0 = off)."""
    xyz = gim.xyz
    if smooth > 0:
        from gimdiff_cli.mesh.smooth import smooth_positions

        xyz = smooth_positions(xyz, gim.mask, gim.chart, iterations=smooth)
    parts, _ = triangulate_gim(xyz, gim.mask, gim.chart, max_edge_ratio=max_edge_ratio)
    mesh = MeshParts(parts=parts, texture=bleed_texture(gim.albedo, gim.mask))
    if stitch:
        from gimdiff_cli.mesh.stitch import stitch as zipper

        mesh = zipper(mesh)
    if max_faces is not None:  # after stitching: decimation keeps borders where it can
        from gimdiff_cli.mesh.decimate import decimate

        before = _open_length(mesh) if stitch else 0.0
        mesh = decimate(mesh, max_faces)
        if stitch and _open_length(mesh) > 1.05 * before:
            mesh = zipper(mesh)  # a small budget had to simplify borders too: zipper the coarser seams
    if merge_parts:
        mesh = mesh.merged()
    return mesh.with_normals(crease_angle) if normals else mesh


def _open_length(mesh: MeshParts) -> float:
    from gimdiff_cli.mesh.stitch import open_boundary_length

    if not mesh.parts:
        return 0.0
    merged = mesh.merged().parts[0]
    return open_boundary_length(merged.vertices, merged.faces)
