"""Meshing: a field's level set as a closed triangle mesh (marching-cubes backends).

Follows :mod:`scaffold.fields`; the mesh type and its checks are
:mod:`scaffold.geometry.mesh`.
"""
