"""Mesh extraction (paper 4.2): occupancy grids evaluated coarse-to-fine around a threshold band
(:mod:`refu.extraction.grid`), marching cubes at tau with per-vertex colours and gammas queried from the
field, and export (:mod:`refu.extraction.mesh`), vertex colours from views (:mod:`refu.extraction.views`),
and :class:`~refu.extraction.surfaces.Surfaces`, the one owner of a reconstruction's grids, cached volumes
and mesh colouring rules, which answers "mesh ``name`` at tau". Typical use, for one subject's field::

    query = field.query_fn(condition.select(0))
    grid = evaluate_coarse_to_fine(query, resolution=256)
    mesh = extract_mesh(grid, 0.5, query=query)
    mesh.export("subject.ply")
"""

from refu.extraction.grid import DEFAULT_BAND, OccupancyGrid, evaluate_coarse_to_fine, evaluate_dense
from refu.extraction.mesh import (EmptyMeshError, ExtractedMesh, ThresholdOutsideBandError, extract_mesh,
                                  extract_region, keep_large_components)
from refu.extraction.surfaces import MESH_FIELDS, MESH_NAMES, MeshRule, Surfaces

__all__ = ["DEFAULT_BAND", "MESH_FIELDS", "MESH_NAMES", "EmptyMeshError", "ExtractedMesh", "MeshRule", "OccupancyGrid",
           "Surfaces", "ThresholdOutsideBandError", "evaluate_coarse_to_fine", "evaluate_dense", "extract_mesh",
           "extract_region", "keep_large_components"]
