"""Mechanical check of a design: linear elasticity on its voxels with Warp's finite elements.

* :mod:`~scaffold.mechanics.materials` -- isotropic materials (named table with sources);
* :mod:`~scaffold.mechanics.model` -- voxel models from a design, a unit cell, a mesh or an array;
* :mod:`~scaffold.mechanics.elasticity` -- the ``warp.fem`` solve: compression between platens
  (effective modulus, reaction force, von Mises field) and periodic homogenisation;
* :mod:`~scaffold.mechanics.curve` -- modulus against relative density, Gibson-Ashby fit.

Units: millimetres, MPa, newtons (so stresses are MPa and energies mJ). Volumes ``[z, y, x]``.
"""

from scaffold import _callable_module

_callable_module("mechanics")  # scaffold.mechanics(...) is scaffold.api.mechanics(...)
