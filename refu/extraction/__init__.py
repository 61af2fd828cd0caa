"""Mesh extraction (paper 4.2): occupancy grids evaluated coarse-to-fine around a threshold band
(:mod:`refu.extraction.grid`), marching cubes at tau with per-vertex colours and gammas queried from the
field, and export (:mod:`refu.extraction.mesh`). Typical use, for one subject's field::

    query = field.query_fn(condition.select(0))
    grid = evaluate_coarse_to_fine(query, resolution=256)
    mesh = extract_mesh(grid, 0.5, query=query)
    mesh.export("subject.ply")
"""

from refu.extraction.grid import DEFAULT_BAND, OccupancyGrid, evaluate_coarse_to_fine, evaluate_dense
from refu.extraction.mesh import (EmptyMeshError, ExtractedMesh, ThresholdOutsideBandError, extract_mesh,
                                  keep_large_components)

__all__ = ["DEFAULT_BAND", "EmptyMeshError", "ExtractedMesh", "OccupancyGrid", "ThresholdOutsideBandError",
           "evaluate_coarse_to_fine", "evaluate_dense", "extract_mesh", "keep_large_components"]
