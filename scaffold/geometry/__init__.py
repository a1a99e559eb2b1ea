"""The shapes every stage passes on: the indexed triangle mesh (:class:`Mesh`), its
measures and its checks (watertight, Euler number, bodies, self-intersections).

The ground floor of the compute stages: design (a mesh domain is checked here), meshing
(which makes meshes), generation, mechanics and I/O import it; it imports only
:mod:`kernels` and :mod:`scaffold.runtime.device`.
"""
