"""Multi-chart geometry image -> triangle mesh parts (Sander et al. 2003; paper section 3.3.4).

Every valid pixel that a triangle uses is a vertex. Each 2x2 block of pixels

    a b        a = (i, j)      b = (i, j + 1)
    c d        c = (i + 1, j)  d = (i + 1, j + 1)

gives, when all four are valid and of one chart, two triangles split along one diagonal (the
`diagonal` rule below); when exactly three valid pixels of one chart remain (the fourth invalid
or of another chart), the one triangle they form; otherwise none. Blocks never wrap around the
image border. Triangles are counter-clockwise in texture space (u right, v up), so a chart whose
texture-space winding faces outwards (as `gimdiff convert` stores every chart) gets outward normals.

The four possible triangles of a block are exactly the two of each diagonal split,

    (a, c, d), (a, d, b)   split on a-d      (a, c, b), (b, c, d)   split on b-c

so each is emitted where its three corners agree on a chart and either the fourth corner does
not (the 3-valid cases) or all four agree and the rule chose its diagonal. Rules (`DIAGONALS`):
"fixed" always a-d; "shorter" the shorter 3D diagonal (Sander's and the paper's; a-d on a tie);
"longer" the longer one; "planar" the split whose two triangles are the more coplanar (the larger
cosine between their normals; a-d on a tie); "crease" (the default) the diagonal along which the
surface bends less, |(a' + d') - (a + d)| against |(b' + c') - (b + c)| with a', d', b', c' the
pixels one step beyond each corner along its diagonal: that is the chord's own error, up to a
constant, so a fold or a ridge is split along itself and a stretched but curved chart along its
shorter diagonal; where a pixel beyond is missing (chart borders), the longer diagonal. Across a
fold the shorter diagonal is the chord that cuts it; the planar split cuts it too when it runs
through two corners. docs/mesh.md has the measurements behind the default.

Mesh hygiene. A triangle no higher than DEGENERATE_HEIGHT pixel spacings over a base of one
spacing (doubled area at most DEGENERATE_HEIGHT squared spacings; the spacing is the median
4-neighbour distance in full blocks) is degenerate and never emitted: `gimdiff convert` writes
the pixels of its boundary ring at their closest point on the chart's outline, so several share
a corner's position or lie on one straight outline edge (0.8 % of the faces of DamagedHelmet at
768 px, 2.9 % at 256, had zero area). Before that, a block whose rule split has a degenerate
triangle takes the other split where that one has none and does not fold over (its triangles'
normals within 120 degrees), and a split that folds over loses to one with a degenerate
triangle: a block whose diagonal corners coincide has no area, and its other split would be a
triangle and its mirror image. Vertices are then only the pixels that some kept triangle uses,
so no vertex is left without a face.

The jump guard (`max_edge_ratio` k > 0) then drops every triangle with an edge longer than k times
its chart's reference spacing: the median 3D distance between 4-neighbour pixels of the chart, or
of the whole object where that is larger (a squeezed sliver chart has a tiny median of its own).
A generated GIM's pixels can jump across space inside one chart, and the faces across such a jump
span parts. docs/mesh.md has the measurements behind the default k = 16.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gimdiff_cli.mesh.normals import DEGENERATE_HEIGHT
from gimdiff_cli.mesh.parts import MeshPart, MeshParts, label_mask_components
from gimdiff_cli.mesh.smooth import DEFAULT_CREASE_ANGLE as DEFAULT_SMOOTH_CREASE_ANGLE
from gimdiff_cli.mesh.smooth import DEFAULT_RADIUS as DEFAULT_SMOOTH_RADIUS
from gimdiff_cli.mesh.spacing import compact_labels, reference_spacing
from gimdiff_cli.mesh.texture import bleed_texture


# Real converted meshes (../shared/meshes at 256 and 512 px) have faces up to 16.4 reference
# spacings long (spot's stretched islands): 16 drops 1 face of 3.7M over 18 GIMs (docs/mesh.md).
DEFAULT_MAX_EDGE_RATIO = 16.0
DIAGONALS = ("fixed", "shorter", "longer", "planar", "crease")
DEFAULT_DIAGONAL = "crease"
# A split whose two triangles' normals are further apart than this (cosine; 120 degrees) folds
# its quad over onto itself.
_FOLD_COS = -0.5
# The four candidate triangles of a block, as corners.
_TRIANGLES = ("acd", "adb", "acb", "bcd")
_CHUNK = 1 << 15  # blocks per chunk of the geometry tests: their temporaries stay in cache


def triangulate_gim(
    xyz: np.ndarray, mask: np.ndarray, chart: np.ndarray | None = None, max_edge_ratio: float = 0.0,
    diagonal: str = DEFAULT_DIAGONAL,
) -> tuple[list[MeshPart], np.ndarray]:
    """Triangulate a GIM into one part per chart.

    xyz: (H, W, 3) float32 positions; mask: (H, W) bool; chart: (H, W) int ids >= 0 inside the
    mask (-1 outside), or None to use the 4-connected components of the mask. max_edge_ratio:
    the jump guard's k (module docstring; 0 = off; extract_mesh turns it on). diagonal: the split
    rule of full blocks, one of DIAGONALS. Degenerate triangles are never emitted, and a vertex
    is a valid pixel that a kept triangle uses (no vertex is left without a face).
    Returns (parts, pixel_of_vertex): parts in increasing chart id, named part_000, ...; charts
    that yield no triangle are left out (their pixels cannot form a surface). pixel_of_vertex is
    (sum V,) int64, the flat pixel index (i * W + j) of every vertex, parts concatenated in order.
    """
    if diagonal not in DIAGONALS:
        raise ValueError(f"diagonal rule {diagonal!r} is not one of {', '.join(DIAGONALS)}")
    xyz = np.asarray(xyz, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    labels = label_mask_components(mask) if chart is None else np.where(mask, chart, -1)
    labels, num_labels = compact_labels(labels)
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
    alone = {  # triangle -> blocks whose three valid pixels of one chart are exactly its corners
        "acd": acd & ~ab,
        "adb": a_ok & ad & ab & ~ac,
        "acb": a_ok & ac & ab & ~ad,
        "bcd": b_ok & (b == c) & (b == d) & ~ab,
    }
    keep = np.stack([alone[t] for t in _TRIANGLES])  # (4, n): which candidate triangles to emit
    limit2 = None
    if max_edge_ratio > 0:
        limit2 = np.square(np.float32(max_edge_ratio) * reference_spacing(xyz, labels, num_labels))
    geometry = _Blocks(xyz, flat, h, w)
    # Degenerate: no higher than DEGENERATE_HEIGHT spacings over a base of one spacing, that is a
    # doubled area of at most DEGENERATE_HEIGHT squared spacings (compared squared).
    tiny2 = np.float32(DEGENERATE_HEIGHT * geometry.spacing2(np.flatnonzero(all4))) ** 2
    # In chunks of blocks, so that the few dozen temporaries per block stay in cache; every block
    # is computed, empty ones too: plain slices of the image cost less than gathering the others.
    for lo in range(0, n, _CHUNK):
        rows = slice(lo, min(lo + _CHUNK, n))
        tri = _Candidates(geometry, rows)
        proper = tri.area2 > tiny2  # (4, m)
        split_ad = _choose_split(diagonal, tri, proper)
        chosen = keep[:, rows]
        chosen[:2] |= all4[rows] & split_ad
        chosen[2:] |= all4[rows] & ~split_ad
        chosen &= proper
        if limit2 is not None:
            label = np.maximum(np.stack([a[rows]] * 3 + [b[rows]]), 0)  # a "bcd" triangle lacks a
            chosen &= tri.longest2() <= limit2[label]
    offset = {"a": 0, "b": 1, "c": w, "d": w + 1}
    used = np.zeros(h * w, bool)  # the pixels a kept triangle uses: shifted ORs, no scattering
    for corners, kept in zip(_TRIANGLES, keep):
        for corner in corners:
            used[offset[corner]:offset[corner] + n] |= kept
    faces_px = np.empty((int(keep.sum()), 3), np.int32)
    face_label = np.empty(len(faces_px), np.int32)
    start = 0
    for corners, kept in zip(_TRIANGLES, keep):
        p0 = np.flatnonzero(kept).astype(np.int32)
        rows = slice(start, start + len(p0))
        for k, corner in enumerate(corners):
            faces_px[rows, k] = p0 + offset[corner]
        face_label[rows] = np.take(flat, p0 + offset[corners[0]])
        start += len(p0)
    return _split_parts(xyz, labels, num_labels, faces_px, face_label, used)


class _Blocks:
    """Positions and labels of a GIM laid out for the 2x2 blocks' geometry: one flat float32 array
    per coordinate and the flat labels, each padded by P = 2W + 2 pixels (label -1) on either side,
    so that every pixel a block's tests read, up to one beyond its corners along the diagonals, is
    a plain shifted slice (no gathering)."""

    def __init__(self, xyz: np.ndarray, flat: np.ndarray, h: int, w: int):
        self.h, self.w, self.pad = h, w, 2 * w + 2
        padded = np.zeros((3, h * w + 2 * self.pad), np.float32)
        padded[:, self.pad:self.pad + h * w] = xyz.reshape(-1, 3).T
        self.coords = tuple(padded)  # x, y, z rows
        self.labels = np.full(h * w + 2 * self.pad, -1, flat.dtype)
        self.labels[self.pad:self.pad + h * w] = flat

    def at(self, rows: slice, offset: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The positions (x, y, z), (m,) each, of the pixels `offset` from the corner a of the
        blocks in `rows` (a range of flat indices of corner a)."""
        lo = rows.start + self.pad + offset
        return tuple(c[lo:lo + rows.stop - rows.start] for c in self.coords)

    def label_at(self, rows: slice, offset: int) -> np.ndarray:
        """(m,) the labels of those pixels (-1 beyond the image)."""
        lo = rows.start + self.pad + offset
        return self.labels[lo:lo + rows.stop - rows.start]

    def spacing2(self, full: np.ndarray) -> float:
        """The squared pixel spacing: the median squared 4-neighbour distance inside the full
        blocks `full` (flat index of corner a), from a strided sample of ~2^16 pairs (plenty to
        pin a median down for a tolerance); 0 without any."""
        sample = full[::max(1, len(full) >> 15)] + self.pad
        if not len(sample):
            return 0.0
        pairs = [_sub([c[sample + o] for c in self.coords], [c[sample] for c in self.coords]) for o in (1, self.w)]
        return float(np.median(np.concatenate([_dot(e, e) for e in pairs])))


class _Candidates:
    """The four candidate triangles of the blocks in `rows` (a range of flat indices of corner
    a), in _TRIANGLES order. Vectors are (x, y, z) tuples of (m,) float32 arrays.

    corner: "a".."d" -> positions; normal: 4 doubled-area vectors (q - p) x (r - p) of the
    triangles (p, q, r); area2: (4, m) their squared lengths."""

    def __init__(self, blocks: _Blocks, rows: slice):
        self.blocks, self.rows = blocks, rows
        self.corner = {k: blocks.at(rows, o) for k, o in zip("abcd", (0, 1, blocks.w, blocks.w + 1))}
        a, b, c, d = (self.corner[k] for k in "abcd")
        ab, ac, ad = _sub(b, a), _sub(c, a), _sub(d, a)
        # Each from its own corners: a 3-valid block's fourth pixel may lie anywhere (0 outside
        # the mask), and the identity acd + adb = acb + bcd would cancel catastrophically there.
        self.normal = [_cross(ac, ad), _cross(ad, ab), _cross(ac, ab), _cross(_sub(c, b), _sub(d, b))]
        self.area2 = np.stack([_dot(n, n) for n in self.normal])

    def cosines(self) -> tuple[np.ndarray, np.ndarray]:
        """(m,) cosines between the normals of the two triangles of split a-d and of split b-c
        (0 where one has no area)."""
        out = []
        for i, j in ((0, 1), (2, 3)):
            norm = np.sqrt(self.area2[i] * self.area2[j])
            out.append(_dot(self.normal[i], self.normal[j]) / np.where(norm > 0, norm, 1))
        return out[0], out[1]

    def squared(self, edge: str) -> np.ndarray:
        """(m,) squared length of the edge between two corners, e.g. "ad"."""
        e = _sub(self.corner[edge[1]], self.corner[edge[0]])
        return _dot(e, e)

    def longest2(self) -> np.ndarray:
        """(4, m) squared length of each candidate triangle's longest edge."""
        sq = {e: self.squared(e) for e in ("ab", "ac", "ad", "bc", "bd", "cd")}
        return np.stack([np.maximum(np.maximum(sq[x], sq[y]), sq[z]) for x, y, z in
                         (("ac", "cd", "ad"), ("ad", "bd", "ab"), ("ac", "bc", "ab"), ("bc", "cd", "bd"))])

    def bends(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """How far the surface bends along each diagonal line: |(a' + d') - (a + d)|^2, a' and d'
        the pixels beyond a and d on the line through them (0 where that line is straight and
        evenly sampled; (2 L^2 f'')^2 along a curve f, L the diagonal, whose chord is off by
        L^2 |f''| / 8), and alike for b-c -> (bend_ad (m,), bend_bc (m,), ok (m,): where all four
        pixels beyond are valid pixels of the block's chart)."""
        blocks, rows, w = self.blocks, self.rows, self.blocks.w
        j = np.arange(rows.start, rows.stop) % w
        ok = (j >= 1) & (j + 2 < w)  # rows beyond the image read the padding's -1
        label = blocks.label_at(rows, 0)
        out = []
        for (x, ox), (y, oy) in ((("a", -w - 1), ("d", 2 * w + 2)), (("b", -w + 2), ("c", 2 * w - 1))):
            ok &= (blocks.label_at(rows, ox) == label) & (blocks.label_at(rows, oy) == label)
            e = _sub(_add(blocks.at(rows, ox), blocks.at(rows, oy)), _add(self.corner[x], self.corner[y]))
            out.append(_dot(e, e))
        return out[0], out[1], ok


def _add(u, v):
    return tuple(p + q for p, q in zip(u, v))


def _sub(u, v):
    return tuple(p - q for p, q in zip(u, v))


def _cross(u, v):
    """Cross products of (x, y, z) vectors of (m,) arrays."""
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _dot(u, v) -> np.ndarray:
    """(m,) dot products of (x, y, z) vectors of (m,) arrays."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _choose_split(rule: str, tri: _Candidates, proper: np.ndarray) -> np.ndarray:
    """(m,) True where a block splits on a-d (module docstring). Splits rank as: both triangles
    proper and not folded over > one degenerate triangle > folded over; the rule decides within a
    rank. proper: (4, m) the candidate triangles that are not degenerate, _TRIANGLES order."""
    cos_ad, cos_bc = tri.cosines()
    if rule == "fixed":
        by_rule = np.ones(len(cos_ad), bool)
    elif rule == "planar":
        by_rule = cos_ad >= cos_bc
    else:
        ad, bc = tri.squared("ad"), tri.squared("bc")
        by_rule = ad <= bc if rule == "shorter" else ad >= bc
        if rule == "crease":  # the flatter diagonal where both are known and differ, else the longer
            bend_ad, bend_bc, ok = tri.bends()
            by_rule = np.where(ok & (bend_ad != bend_bc), bend_ad < bend_bc, by_rule)
    rank_ad = np.where(proper[0] & proper[1], np.where(cos_ad > _FOLD_COS, 2, 0), 1)
    rank_bc = np.where(proper[2] & proper[3], np.where(cos_bc > _FOLD_COS, 2, 0), 1)
    return np.where(rank_ad == rank_bc, by_rule, rank_ad > rank_bc)


def _split_parts(xyz, labels, num_labels, faces_px, face_label, used):
    """Group vertices (the pixels `used` (H W,) bool, those that faces use) and faces by label;
    renumber faces into each part."""
    h, w = labels.shape
    flat = labels.ravel()
    pix = np.flatnonzero(used).astype(np.int32)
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


def extract_mesh(gim, merge_parts: bool = False, normals: bool = True, stitch: bool = False,
                 crease_angle: float | None = None, max_faces: int | None = None, smooth: int = 0,
                 max_edge_ratio: float = DEFAULT_MAX_EDGE_RATIO, diagonal: str = DEFAULT_DIAGONAL,
                 smooth_radius: int = DEFAULT_SMOOTH_RADIUS,
                 smooth_crease_angle: float = DEFAULT_SMOOTH_CREASE_ANGLE) -> MeshParts:
    """A GeometryImage -> its textured mesh: one part per chart (or one merged part), UVs at pixel
    centres, the albedo bled into the background so that filtering never samples it, smooth
    vertex normals unless `normals` is False (hard edges split off beyond `crease_angle` degrees),
    chart seams zippered when `stitch` is True (mesh/stitch.py; the commands do both by default),
    and at most `max_faces` faces when given (mesh/decimate.py; before the zipper, and again after
    it where its fans went over the budget). `smooth` > 0 first smooths the positions within
    each chart for that many iterations (mesh/smooth.py) in windows of (2 `smooth_radius` + 1)^2
    pixels, neighbours across a crease sharper than `smooth_crease_angle` degrees not counting
    (180: no crease test); `max_edge_ratio` is the jump guard
    (0 = off) and `diagonal` the split rule of full 2x2 blocks (triangulate_gim)."""
    xyz, scale, offset = _unit_frame(gim.xyz, gim.mask)
    if smooth > 0:
        from gimdiff_cli.mesh.smooth import smooth_positions

        xyz = smooth_positions(xyz, gim.mask, gim.chart, iterations=smooth, radius=smooth_radius,
                               crease_angle=smooth_crease_angle)
    parts, _ = triangulate_gim(xyz, gim.mask, gim.chart, max_edge_ratio=max_edge_ratio, diagonal=diagonal)
    mesh = MeshParts(parts=parts, texture=bleed_texture(gim.albedo, gim.mask))
    if max_faces is not None:
        from gimdiff_cli.mesh.decimate import decimate

        # Before stitching: the zipper doubles the vertices along every seam, which the
        # decimator holds in its first pass (FlightHelmet at 512 px and 5000 faces: Chamfer
        # 0.85 % that way round, 0.09 % this way). Its borders keep original border vertices, so
        # the coarser seams still zipper exactly.
        mesh = _tidy(decimate(mesh, max_faces))
    if stitch:
        from gimdiff_cli.mesh.stitch import stitch as zipper

        mesh = zipper(mesh)
        if max_faces is not None and mesh.num_faces > max_faces:  # the zipper's fans
            from gimdiff_cli.mesh.decimate import decimate

            mesh = _tidy(decimate(mesh, max_faces))
    if merge_parts:
        mesh = mesh.merged()
    mesh = mesh.with_normals(crease_angle) if normals else mesh
    if scale == 1.0 and not offset.any():
        return mesh
    return replace(mesh, parts=[replace(p, vertices=(p.vertices * scale + offset).astype(p.vertices.dtype))
                                for p in mesh.parts])


# Extraction's arithmetic is float32 (cross products, squared lengths and areas): past lengths of
# about 1e9 their fourth powers overflow, and under about 1e-10 they underflow (a chair GIM at 1e12
# lost 10 of 2167 faces, at 1e-20 or 1e18 all of them). It runs on the positions brought to an
# extent in [1, 2) by a power of two (exact: the same bits, shifted) and, for an object far from
# the origin, moved to it; the parts go back to the GIM's units at the end.
FAR_FROM_ORIGIN = 4.0  # in extents: a centre farther than this is moved to the origin


def _unit_frame(xyz: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """(H, W, 3) positions -> (positions with their valid pixels' extent in [1, 2), scale, offset
    (3,) float64) such that xyz = result * scale + offset. Unit-box GIMs (every generated one)
    come back as they are, scale 1 and offset 0."""
    offset = np.zeros(3)
    inside = xyz[mask].astype(np.float64)
    inside = inside[np.isfinite(inside).all(axis=1)]
    if not len(inside):
        return xyz, 1.0, offset
    lo, hi = inside.min(axis=0), inside.max(axis=0)
    extent = float((hi - lo).max())
    if not 0 < extent < np.inf:
        return xyz, 1.0, offset
    scale = 2.0 ** np.floor(np.log2(extent))
    centre = (lo + hi) / 2
    if np.abs(centre).max() > FAR_FROM_ORIGIN * extent:
        offset = centre.astype(xyz.dtype).astype(np.float64)  # representable in the GIM's dtype
    if scale == 1.0 and not offset.any():
        return xyz, 1.0, offset
    return ((xyz.astype(np.float64) - offset) / scale).astype(xyz.dtype), float(scale), offset


def _tidy(mesh: MeshParts) -> MeshParts:
    """mesh without degenerate faces (normals.degenerate_faces at its median edge length) and
    without vertices that no face uses; parts left without faces are dropped."""
    from gimdiff_cli.mesh.normals import degenerate_faces
    from gimdiff_cli.mesh.stitch import spacing

    step = spacing(mesh)
    parts = []
    for part in mesh.parts:
        faces = part.faces[~degenerate_faces(part.vertices, part.faces, step)]
        used, local = np.unique(faces, return_inverse=True)
        if not len(used):
            continue
        parts.append(replace(part, vertices=part.vertices[used], faces=local.reshape(-1, 3).astype(part.faces.dtype),
                             uv=None if part.uv is None else part.uv[used],
                             normals=None if part.normals is None else part.normals[used]))
    return replace(mesh, parts=parts)
