"""Synthetic clothed humans on the Anny body: regions of the body, garment geometry, subject assembly.

A subject is built as one solid: the posed body's signed distance field on a metric voxel grid, offset
outwards inside each garment's coverage (with wrinkle-like displacement), united with analytic
skirts, hair and shoe soles, then meshed by marching cubes (watertight by construction) and coloured
per vertex from the layer each vertex belongs to, evaluated at its rest-pose position so patterns
follow the pose (colours: `refu.data.textures`).
"""
