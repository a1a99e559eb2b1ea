"""Mechanical check of a design: linear elasticity on its voxels, matrix-free or with warp.fem.

* :mod:`~scaffold.mechanics.materials` -- isotropic materials (named table with sources);
* :mod:`~scaffold.mechanics.model` -- voxel models from a design, a unit cell, a mesh or an array;
* :mod:`~scaffold.mechanics.elasticity` -- compression between platens (effective modulus,
  reaction force, von Mises field) and periodic homogenisation; the assembled ``warp.fem``
  system (the reference);
* :mod:`~scaffold.mechanics.voxel_fe` -- the matrix-free operator, geometric multigrid and CG
  that solve a compression by default;
* :mod:`~scaffold.mechanics.convergence` -- the modulus at 2-3 voxel sizes, Richardson's limit;
* :mod:`~scaffold.mechanics.curve` -- modulus against relative density, Gibson-Ashby fit.

Units: millimetres, MPa, newtons (so stresses are MPa and energies mJ). Volumes ``[z, y, x]``.
"""

from scaffold import _callable_module

_callable_module("mechanics")  # scaffold.mechanics(...) is scaffold.api.functions.mechanics(...)
