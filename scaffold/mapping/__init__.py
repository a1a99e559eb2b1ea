"""Hex mapping (Shi et al. 2018): TPMS cells mapped into irregular hexahedral meshes.

* :mod:`~scaffold.mapping.hexmesh` - the 8-node hexahedral mesh, its geometry, element
  checks and built-in meshes;
* :mod:`~scaffold.mapping.sampling` - volumes sampled at points and per element;
* :mod:`~scaffold.mapping.mapped` - the mapped field, its levels and the generation;
* :mod:`~scaffold.mapping.bionic` - the bionic scaffold: the envelope and the element
  targets from a bone scan.

Follows generation and imaging; the hex-mesh file format is :mod:`scaffold.io.hexmesh`.
"""
