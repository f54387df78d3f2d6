"""Mesh -> GIM conversion: loading and normalisation, charts from the mesh's own UV atlas (seams,
folds, mirroring), equal-area layout and packing, rasterisation, and the batch runner. numpy only
(plus scipy, trimesh and, for faces without UVs, xatlas)."""
