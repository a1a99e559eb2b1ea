"""Fields on voxel grids: a design's solid function (Warp), the porosity -> level
calibration of each surface, and the loose-piece / closed-pore cleanup of a field.

* :mod:`~scaffold.fields.solid` - solid functions and their voxel porosity;
* :mod:`~scaffold.fields.calibration` - levels for porosities, the reachable range;
* :mod:`~scaffold.fields.islands` - loose solid pieces and closed pores removed.

Follows :mod:`scaffold.design`.
"""
