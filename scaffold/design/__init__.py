"""Lattice design and grading: what to build, as frozen specs in millimetres.

* :mod:`~scaffold.design.surfaces` - the names a design chooses from (surfaces, kinds);
* :mod:`~scaffold.design.specs` - :class:`Lattice`, :class:`Domain` and :class:`Grid`;
* :mod:`~scaffold.design.grading` - what varies in space: sampled maps, blends, fractal
  pores and the grading specs a user types.

Imports only :mod:`scaffold.geometry` (a mesh domain's checks) from the stages.
"""
