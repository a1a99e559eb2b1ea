"""Re-create the small hexahedral test meshes of this folder (run from the repository root).

* ``hex_perturbed.vtu``: a 3 x 3 x 3 lattice over a 6 mm cube whose 8 inner nodes are moved by up
  to 0.4 mm (seeded), with per-element ``porosity`` cell data rising linearly along x from 0.60 to
  0.75.
* ``hex_inverted.inp``: Abaqus C3D8 lattice of 2 x 2 x 2 elements whose element 5 (0-based) has
  its bottom and top faces swapped (inside out).
"""

import numpy as np

from scaffold.io.hexmesh import write_hex_mesh
from scaffold.mapping.hexmesh import HexMesh, boundary_nodes, structured_lattice


def perturbed() -> HexMesh:
    m = structured_lattice((6.0, 6.0, 6.0), (3, 3, 3))
    inner = ~boundary_nodes(m)
    p = m.points.copy()
    p[inner] += np.random.default_rng(7).uniform(-0.4, 0.4, (int(inner.sum()), 3))
    centre_x = m.points[m.cells].mean(axis=1)[:, 0]
    porosity = 0.60 + 0.15 * (centre_x - 1.0) / 4.0
    return HexMesh(points=p, cells=m.cells, porosity=porosity)


def inverted() -> HexMesh:
    m = structured_lattice((4.0, 4.0, 4.0), (2, 2, 2))
    cells = m.cells.copy()
    cells[5] = cells[5][[4, 5, 6, 7, 0, 1, 2, 3]]
    return HexMesh(points=m.points, cells=cells)


if __name__ == "__main__":
    write_hex_mesh("tests/data/hex_perturbed.vtu", perturbed())
    write_hex_mesh("tests/data/hex_inverted.inp", inverted())
