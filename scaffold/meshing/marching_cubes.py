"""Marching cubes: a field's level set as a triangle mesh, from several backends.

Backends are a registry (``MESHERS``): ``'skimage'`` (scikit-image's Lewiner marching cubes, with
``allow_degenerate=False`` so no zero-area triangle breaks watertightness) and ``'vtk'`` (VTK's
flying edges, the ``fast`` extra) on the CPU; ``'fused'`` (this package's Warp kernels,
:mod:`kernels.isosurface`: count, prefix sums, emit, vertices in mm and wound outwards on the
field's device) for CUDA; ``'warp'`` (Warp's own marching cubes). Vertices come out in mm, as
``(x, y, z)``; triangles are wound counter-clockwise seen from outside the solid.
"""

from __future__ import annotations

import functools

import numpy as np

from scaffold.design.specs import Grid
from scaffold.geometry.mesh import Mesh


def _drop_degenerate(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces with a repeated vertex index or position (zero area) removed."""
    f = faces
    same = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    v0, v1, v2 = vertices[f[:, 0]], vertices[f[:, 1]], vertices[f[:, 2]]
    same |= (v0 == v1).all(1) | (v1 == v2).all(1) | (v2 == v0).all(1)
    return f[~same] if same.any() else f


def _orient_outwards(vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    mesh = Mesh(vertices, faces)
    if len(faces) and mesh.volume_mm3 < 0:
        mesh = Mesh(vertices, np.ascontiguousarray(faces[:, ::-1]))
    return mesh


_EMPTY = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))

# Backends return vertices in *index units* (x, y, z) of the array they were given and faces;
# :func:`marching_cubes` turns indices into millimetres in one place, so a vertex on a plane two
# bricks share gets bitwise the same coordinates from both.


def _mc_skimage(field):
    from skimage.measure import marching_cubes

    data = field if isinstance(field, np.ndarray) else field.numpy()
    if data.min() > 0 or data.max() <= 0:
        return _EMPTY
    verts, faces, _, _ = marching_cubes(data, level=0.0, allow_degenerate=False, method="lewiner")
    return verts[:, ::-1], faces.astype(np.int64)


def _mc_warp(field):
    from scaffold.runtime.device import warp

    wp = warp()
    from warp.geometry import IsoSurfaceMarchingCubes

    if isinstance(field, np.ndarray):
        field = wp.array(field, dtype=float, device="cpu")
    verts, indices = IsoSurfaceMarchingCubes.extract(field, 0.0)
    return verts.numpy()[:, ::-1], indices.numpy().reshape(-1, 3).astype(np.int64)


def _mc_vtk(field):
    """VTK's flying edges (the ``fast`` extra), threaded over the CPU's cores."""
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkCommonCore import vtkSMPTools
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkFiltersCore import vtkFlyingEdges3D

    data = np.ascontiguousarray(field if isinstance(field, np.ndarray) else field.numpy())
    if data.min() > 0 or data.max() <= 0:
        return _EMPTY
    if vtkSMPTools.GetBackend() == "Sequential":
        vtkSMPTools.SetBackend("STDThread")
    image = vtkImageData()
    nz, ny, nx = data.shape
    image.SetDimensions(nx, ny, nz)  # VTK's points run x fastest, as [z, y, x] C order does
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(data.ravel(), deep=False))
    fe = vtkFlyingEdges3D()
    fe.SetInputData(image)
    fe.SetValue(0, 0.0)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.ComputeScalarsOff()
    fe.InterpolateAttributesOff()
    fe.Update()
    out = fe.GetOutput()
    verts = numpy_support.vtk_to_numpy(out.GetPoints().GetData())
    faces = numpy_support.vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    return verts, faces.astype(np.int64)


FUSED_SLAB_NODES = (2**31 - 1) // 5
"""Nodes per prefix-sum slab of the fused backend: at most 5 triangles a cell, so a slab's
counts never overflow int32."""


@functools.cache
def _fused_tables(device: str):
    from kernels import isosurface as iso
    from scaffold.runtime.device import warp

    wp = warp()
    tables = iso.CaseTables()
    tables.tri_start = wp.array(iso.TRI_START, dtype=int, device=device)
    tables.tri_edges = wp.array(iso.TRI_EDGES, dtype=int, device=device)
    tables.edge_node = wp.array(iso.EDGE_NODE, dtype=int, device=device)
    return tables


def _mesh_arrays(nv: int, nt: int, device):
    """Uninitialised ``(points, faces)`` for ``nv`` vertices and ``nt`` triangles on ``device``.

    Raises ``ValueError`` if either count is over int32 indices."""
    from scaffold.runtime.device import warp

    if nv >= 2**31 or nt >= 2**31:
        raise ValueError(
            f"the mesh has {nv:,} vertices and {nt:,} triangles, over int32 indices: "
            "mesh in bricks (--max-memory)"
        )
    wp = warp()
    return wp.empty(nv, dtype=wp.vec3, device=device), wp.empty(
        (nt, 3), dtype=wp.int32, device=device
    )


def fused_extract(
    field, origin=(0.0, 0.0, 0.0), voxel: float = 1.0, z0: int = 0, *, threads: int | None = None
):
    """Marching cubes in two kernels on the field's device; the mesh stays there.

    On CUDA one thread per node, with prefix sums over the nodes; on the CPU one thread per
    (z, y) row (:func:`_fused_extract_rows`), the grid's z slabs in parallel threads. Both give
    bitwise the same vertices and faces, in the same order.

    Parameters
    ----------
    field : wp.array3d or (nz, ny, nx) ndarray, float32
        Solid function (solid where ``<= 0``).
    origin : (3,) float [mm]
        Position of node (x, y, z) = (0, 0, 0) of the *grid*; the field starts at grid row ``z0``.
    voxel : float [mm]
    threads : int, optional
        CPU only: z slabs launched in parallel (default one per core; each slab gives the
        same ids and values as one launch over the grid).

    Returns
    -------
    points : wp.array of vec3, (V,) [mm]
    faces : wp.array2d of int32, (F, 3)
        Counter-clockwise seen from outside the solid; no zero-area triangle.

    Raises
    ------
    ValueError
        If the field has 2^31 nodes or more, or the mesh would (int32 indices): mesh it in
        bricks (``--max-memory``).
    """
    from scaffold.runtime.device import warp

    wp = warp()
    nz, ny, nx = field.shape
    nodes = nz * ny * nx
    if nodes >= 2**31:
        raise ValueError(
            f"fused marching cubes takes fewer than 2^31 nodes per brick, got {nodes:,}: "
            "mesh in bricks (--max-memory)"
        )
    if isinstance(field, np.ndarray):
        data = np.ascontiguousarray(field, dtype=np.float32)
        field = wp.array(data, dtype=float, device="cpu", copy=False)  # shared, not copied
    dev = field.device
    if str(dev).startswith("cpu"):
        return _fused_extract_rows(field, origin, voxel, z0, threads=threads)
    return _fused_extract_nodes(field, origin, voxel, z0)


def _fused_extract_nodes(field, origin, voxel: float, z0: int):
    """:func:`fused_extract` with one thread per node and per-node prefix sums (CUDA)."""
    from kernels import isosurface as iso
    from scaffold.runtime.device import warp

    wp = warp()
    nz, ny, nx = field.shape
    nodes = nz * ny * nx
    dev = field.device
    tables = _fused_tables(str(dev))
    codes = wp.empty(field.shape, dtype=wp.uint8, device=dev)
    vcount = wp.empty(nodes, dtype=int, device=dev)
    tcount = wp.empty(nodes, dtype=int, device=dev)
    wp.launch(
        iso.count_kernel, dim=field.shape, inputs=[field, tables.tri_start],
        outputs=[codes, vcount, tcount], device=dev,
    )  # fmt: skip
    voff = wp.empty(nodes, dtype=int, device=dev)
    toff = wp.empty(nodes, dtype=int, device=dev)
    plane = ny * nx
    slab_rows = max(1, FUSED_SLAB_NODES // plane)
    vbase, tbase, nv, nt = [], [], 0, 0
    for r0 in range(0, nz, slab_rows):
        a, b = r0 * plane, min(nz, r0 + slab_rows) * plane
        wp.utils.array_scan(vcount[a:b], voff[a:b], inclusive=False)
        wp.utils.array_scan(tcount[a:b], toff[a:b], inclusive=False)
        vbase.append(nv)
        tbase.append(nt)
        last = np.concatenate([a_[b - 1 : b].numpy() for a_ in (voff, vcount, toff, tcount)])
        nv += int(last[0]) + int(last[1])
        nt += int(last[2]) + int(last[3])
    del vcount, tcount
    points, faces = _mesh_arrays(nv, nt, dev)
    if nt:
        wp.launch(
            iso.emit_kernel,
            dim=field.shape,
            inputs=[
                field, codes, voff, toff,
                wp.array(vbase, dtype=int, device=dev), wp.array(tbase, dtype=int, device=dev),
                slab_rows, tables,
                wp.vec3d(*map(float, origin)), float(voxel), int(z0),
            ],
            outputs=[points, faces],
            device=dev,
        )  # fmt: skip
    return points, faces


def _fused_extract_rows(field, origin, voxel: float, z0: int, *, threads: int | None = None):
    """:func:`fused_extract` on the CPU: one thread per (z, y) row of nodes, z slabs of rows in
    parallel threads (:func:`scaffold.fields.solid.launch_z`).

    A counting pass writes each node's code (one byte) and each row's vertex and triangle
    totals; their exclusive prefix sums over the rows (NumPy, one int per row) give each row's
    first ids; an emitting pass sweeps each row with running counts. Ids are global, so a cell
    on a slab's top reads the next slab's first row with the ids that slab writes there: the
    slabs join without a seam and the mesh is bitwise one launch's.
    """
    from kernels import isosurface as iso
    from scaffold.fields.solid import launch_z
    from scaffold.runtime.device import warp

    wp = warp()
    nz, ny, nx = field.shape
    dev = field.device
    tables = _fused_tables(str(dev))
    codes = wp.empty(field.shape, dtype=wp.uint8, device=dev)
    vrow = wp.empty((nz, ny), dtype=int, device=dev)
    trow = wp.empty((nz, ny), dtype=int, device=dev)
    launch_z(
        iso.count_rows_kernel, (nz, ny), [field, tables.tri_start], [], [codes, vrow, trow], dev,
        threads=threads,
    )  # fmt: skip
    bases = []
    for counts in (vrow.numpy(), trow.numpy()):
        first = np.cumsum(counts.ravel(), dtype=np.int64)
        total = int(first[-1]) if len(first) else 0
        first -= counts.ravel()
        bases.append((first, total))
    (vfirst, nv), (tfirst, nt) = bases
    del vrow, trow
    points, faces = _mesh_arrays(nv, nt, dev)
    if nt:
        as_rows = lambda a: wp.array(a.astype(np.int32).reshape(nz, ny), dtype=int, device=dev)  # noqa: E731
        launch_z(
            iso.emit_rows_kernel,
            (nz, ny),
            [
                field, codes, as_rows(vfirst), as_rows(tfirst), tables,
                wp.vec3d(*map(float, origin)), float(voxel),
            ],
            [],
            [points, faces],
            dev,
            threads=threads,
            z0=int(z0),
        )  # fmt: skip
    return points, faces


def to_host(array) -> np.ndarray:
    """A Warp array's contents as a NumPy array in host memory (a view on the CPU)."""
    return array.numpy()


def _mc_fused(field):
    points, faces = fused_extract(field)
    return to_host(points), to_host(faces)


def _mc_fused_mm(field, grid: Grid, z0: int) -> Mesh:
    points, faces = fused_extract(field, grid.origin, grid.voxel, z0)
    if len(faces) == 0:
        return Mesh(*_EMPTY)
    gpu = str(faces.device).startswith("cuda")
    return Mesh(to_host(points), to_host(faces), on_device=(points, faces) if gpu else None)


MESHERS = {"skimage": _mc_skimage, "vtk": _mc_vtk, "warp": _mc_warp, "fused": _mc_fused}
"""Marching-cubes backend name -> function ``field -> (vertices in index units (x, y, z),
faces)``."""


def vtk_available() -> bool:
    """Whether VTK (the ``fast`` extra) can be imported."""
    import importlib.util

    return importlib.util.find_spec("vtkmodules") is not None


def default_mesher(device: str) -> str:
    """``'fused'`` on every device: this package's kernels, on CUDA one thread per node, on the
    CPU one thread per row in z slabs over all cores (faster there than VTK's flying edges,
    and no extra to install); the same mesh everywhere."""
    return "fused"


def index_to_mm(index_xyz: np.ndarray, grid: Grid, z0: int = 0) -> np.ndarray:
    """Vertex positions in mm (float32) from index units of a brick starting at grid row ``z0``."""
    idx = np.asarray(index_xyz, dtype=np.float64)
    if z0:
        idx = idx + np.array([0.0, 0.0, float(z0)])
    return (idx * grid.voxel + np.asarray(grid.origin)).astype(np.float32)


def _outward_by_gradient(index: np.ndarray, faces: np.ndarray, host: np.ndarray) -> bool:
    """Whether the faces' normals point up the field (out of the solid), by majority of a sample."""
    from scipy.ndimage import map_coordinates

    pick = faces[:: max(1, len(faces) // 256)]
    t = np.asarray(index, np.float64)[pick]
    c = t.mean(axis=1)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    zyx = lambda p: p[:, ::-1].T  # noqa: E731
    ahead = map_coordinates(host, zyx(c + 0.25 * n), order=1, mode="nearest")
    behind = map_coordinates(host, zyx(c - 0.25 * n), order=1, mode="nearest")
    return np.count_nonzero(ahead > behind) * 2 >= len(pick)


def _mc_warp_on_device(field, grid: Grid, z0: int, host) -> Mesh:
    """Warp's marching cubes with the conversion to mm, the winding and the degenerate check done
    on the GPU; only the finished vertices and faces are copied to the host."""
    from kernels.meshes import face_volume_sums, flip_faces, index_to_mm, swap_xz
    from scaffold.runtime.device import warp

    wp = warp()
    from warp.geometry import IsoSurfaceMarchingCubes

    dev = field.device
    index, indices = IsoSurfaceMarchingCubes.extract(field, 0.0)
    nf = len(indices) // 3
    if nf == 0:
        return Mesh(*_EMPTY)
    # Warp's grid axes are the array's (z, y, x): swap to (x, y, z) on the device
    swapped = wp.empty_like(index)
    wp.launch(swap_xz, dim=len(index), inputs=[index], outputs=[swapped], device=dev)
    points = wp.empty_like(index)
    wp.launch(
        index_to_mm,
        dim=len(index),
        inputs=[swapped, wp.vec3(*grid.origin), float(grid.voxel), float(z0)],
        outputs=[points],
        device=dev,
    )
    sums = wp.zeros(4096, dtype=wp.float64, device=dev)
    degenerate = wp.zeros(1, dtype=int, device=dev)
    wp.launch(
        face_volume_sums, dim=nf, inputs=[points, indices], outputs=[sums, degenerate], device=dev
    )
    inward = float(sums.numpy().sum()) < 0
    if host is not None:
        inward = not _outward_by_gradient(swapped.numpy(), indices.numpy().reshape(-1, 3), host)
    if inward:
        wp.launch(flip_faces, dim=nf, inputs=[indices], device=dev)
    xyz = points.numpy()
    faces = indices.numpy().reshape(-1, 3).astype(np.int64)
    if int(degenerate.numpy()[0]):
        faces = _drop_degenerate(xyz, faces)
    return Mesh(xyz, faces)


def marching_cubes(
    field, grid: Grid, *, backend: str | None = None, z0: int = 0, host: np.ndarray | None = None
) -> Mesh:
    """Triangulate the zero level of ``field``, wound outwards, vertices in mm.

    Parameters
    ----------
    field : wp.array3d or (nz, ny, nx) ndarray, float32
        Solid function on ``grid`` (or on a brick of it starting at grid row ``z0``).
    grid : Grid
    backend : {'skimage', 'vtk', 'fused', 'warp'}, optional
        Default: by the field's device (:func:`default_mesher`).
    z0 : int
        Grid row of the field's first row.
    host : (nz, ny, nx) ndarray, optional
        The field on the host. Needed for an open piece (a brick), whose winding is then
        taken from the field's gradient; a closed mesh is wound by its volume's sign.
    """
    if backend is None:
        backend = default_mesher(getattr(field, "device", "cpu"))
    if backend not in MESHERS:
        raise ValueError(f"unknown marching-cubes backend {backend!r}; valid: {', '.join(MESHERS)}")
    if backend == "fused":  # wound by construction; vertices in mm on the device
        return _mc_fused_mm(field, grid, z0)
    if backend == "warp" and str(getattr(field, "device", "cpu")).startswith("cuda"):
        return _mc_warp_on_device(field, grid, z0, host)
    index, faces = MESHERS[backend](field)
    xyz = index_to_mm(index, grid, z0)
    faces = _drop_degenerate(xyz, faces)
    if host is None:
        return _orient_outwards(xyz, faces)
    if len(faces) and not _outward_by_gradient(index, faces, host):
        faces = np.ascontiguousarray(faces[:, ::-1])
    return Mesh(xyz, faces)
