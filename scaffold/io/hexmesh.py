"""Reading and writing 8-node hexahedral meshes through meshio (VTK/VTU, Gmsh, Abaqus, ...).

Coordinates are millimetres. Hexahedra keep the file's corner order, which in every format meshio
reads is converted to VTK's (the order :mod:`kernels.hexmap` documents). Lower-dimensional cells
(faces, edges, points: Gmsh and Abaqus files carry them) are ignored; other volume cells
(tetrahedra, wedges, pyramids) are refused. Quadratic hexahedra (20 or 27 nodes) are used
through their 8 corners, with a warning. Per-element porosity targets are read from cell data
(``porosity`` by default).
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from scaffold.io.files import atomic_write
from scaffold.mapping.hexmesh import HexMesh

HEX_TYPES = {"hexahedron": 8, "hexahedron20": 20, "hexahedron24": 24, "hexahedron27": 27}
"""meshio cell type -> nodes per cell (the first 8 are the corners, in VTK order)."""

OTHER_VOLUME_TYPES = ("tetra", "tetra10", "wedge", "wedge15", "pyramid", "pyramid13", "polyhedron")


def read_hex_mesh(path: str | os.PathLike, *, porosity_key: str | None = "porosity") -> HexMesh:
    """Read the hexahedra of a mesh file.

    Parameters
    ----------
    path : path-like
        Any format meshio reads by extension (``.vtu``, ``.vtk``, ``.msh``, ``.inp``, ``.xdmf``,
        ``.med``, ...). Coordinates in mm.
    porosity_key : str or None
        Cell-data array holding per-element porosity targets (void fraction); ``None`` ignores
        cell data. A missing array is not an error (the mesh then carries no targets).

    Returns
    -------
    HexMesh
        Elements in file order (indices in messages and reports refer to it).

    Raises
    ------
    ValueError
        Unreadable file, no hexahedra, other volume cells, or bad values (naming the element).
    """
    import meshio

    path = Path(path)
    name = path.name
    if not path.is_file():
        raise ValueError(f"hex mesh {path} does not exist")
    said = io.StringIO()  # meshio prints its own errors and warnings: keep them
    try:
        with contextlib.redirect_stderr(said), contextlib.redirect_stdout(said):
            m = meshio.read(path)
    except meshio.ReadError as exc:
        raise ValueError(f"cannot read hex mesh {name}: {exc}") from None
    except SystemExit:  # meshio's XML (VTU) reader exits on malformed files
        detail = " ".join(said.getvalue().split()).removeprefix("Error: ")
        raise ValueError(
            f"cannot read hex mesh {name}: not a valid {path.suffix} file ({detail})"
        ) from None
    except (KeyError, IndexError, ValueError, UnicodeDecodeError, AssertionError) as exc:
        raise ValueError(
            f"cannot read hex mesh {name}: not a mesh file meshio understands "
            f"({type(exc).__name__}: {exc})"
        ) from None
    volume_others = sorted({b.type for b in m.cells if b.type in OTHER_VOLUME_TYPES})
    if volume_others:
        raise ValueError(
            f"hex mesh {name} holds {', '.join(volume_others)} cells; only hexahedra "
            f"({', '.join(HEX_TYPES)}) can carry mapped TPMS cells"
        )
    blocks = [(i, b) for i, b in enumerate(m.cells) if b.type in HEX_TYPES]
    if not blocks:
        found = ", ".join(sorted({b.type for b in m.cells})) or "no cells"
        raise ValueError(f"hex mesh {name} has no hexahedra (found: {found})")
    quadratic = sorted({b.type for _, b in blocks if b.type != "hexahedron"})
    if quadratic:
        warnings.warn(
            f"{name}: {', '.join(quadratic)} elements are used through their 8 corner nodes "
            "(their curved edges become straight)",
            stacklevel=2,
        )
    cells = np.concatenate([np.asarray(b.data)[:, :8] for _, b in blocks]).astype(np.int64)
    porosity = None
    if porosity_key is not None and porosity_key in m.cell_data:
        data = m.cell_data[porosity_key]
        porosity = np.concatenate(
            [
                np.asarray(data[i], dtype=np.float64).reshape(len(b.data), -1)[:, 0]
                for i, b in blocks
            ]
        )
    points = np.asarray(m.points, dtype=np.float64)
    if points.shape[1] == 2:
        raise ValueError(f"hex mesh {name} is 2-D (x y only); hexahedra need x y z")
    return HexMesh(points=points, cells=cells, porosity=porosity, source=name)


def write_hex_mesh(
    path: str | os.PathLike, mesh: HexMesh, *, cell_data: dict | None = None
) -> Path:
    """Write ``mesh`` (and its porosity targets as cell data ``porosity``), atomically.

    Parameters
    ----------
    path : path-like
        Format by extension, as meshio writes it (``.vtu``, ``.vtk``, ``.msh``, ``.inp``, ...).
    cell_data : dict of name -> (E,) array, optional
        More per-element arrays (e.g. achieved porosity).
    """
    import meshio

    path = Path(path)
    data = {}
    if mesh.porosity is not None:
        data["porosity"] = [mesh.porosity]
    for key, value in (cell_data or {}).items():
        value = np.asarray(value, dtype=np.float64)
        if value.shape != (mesh.n_elements,):
            raise ValueError(f"cell data {key!r} needs one value per element ({mesh.n_elements})")
        data[key] = [value]
    out = meshio.Mesh(mesh.points, [("hexahedron", mesh.cells)], cell_data=data)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"cannot write {path}: folder {folder} does not exist")
    with tempfile.TemporaryDirectory(dir=folder, prefix=f".{path.name}.") as tmp:
        scratch = Path(tmp) / path.name
        try:
            meshio.write(scratch, out)
        except (KeyError, meshio.WriteError) as exc:
            raise ValueError(f"cannot write hex mesh {path.name}: {exc}") from None
        with atomic_write(path, "wb") as fh:
            fh.write(scratch.read_bytes())
    return path
