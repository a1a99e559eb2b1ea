"""Indexed triangle meshes: the :class:`Mesh` type, welding triangle soup into one
(:func:`weld_vertices`), its measures (area, signed volume) and its checks
(:func:`check_mesh`: watertight, Euler number, bodies; :func:`self_intersections`; the edges
by their number of faces, :func:`edge_uses`, and each vertex's piece, :func:`vertex_pieces`,
for meshes measured piece by piece), on the host or where the mesh lives (Warp kernels of
:mod:`kernels.components` and :mod:`kernels.meshes`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from dataclasses import field as dataclass_field

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """Indexed triangle mesh.

    Attributes
    ----------
    vertices : (V, 3) float32 [mm]
    faces : (F, 3) int64, or int32 from the ``'fused'`` backend
        Vertex indices, counter-clockwise seen from outside.
    """

    vertices: np.ndarray
    faces: np.ndarray
    on_device: tuple | None = dataclass_field(default=None, repr=False, compare=False)
    """``(points, faces)`` Warp arrays of the same mesh on a GPU, when the mesher made it there:
    :func:`check_mesh` and the measures then run on the device."""

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64 [mm] corner coordinates."""
        return self.vertices.astype(np.float64)[self.faces]

    @functools.cached_property
    def _measures(self) -> tuple[float, float]:
        """(area mm^2, signed volume mm^3): one Warp kernel pass (where the mesh is; on the host
        the arrays are shared, not copied), each triangle and the sums in float64."""
        if self.on_device is not None:
            return _measures_device(*self.on_device)
        if len(self.vertices) < 2**31:
            return _measures_device(*self._host_warp)
        area = volume = 0.0
        step = 1 << 20
        for start in range(0, len(self.faces), step):
            # float32 per triangle (as stored), float64 sums: relative error ~1e-7
            t = self.vertices[self.faces[start : start + step]]
            c = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            area += 0.5 * float(np.sqrt(np.einsum("ij,ij->i", c, c)).sum(dtype=np.float64))
            v = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2]))
            volume += float(v.sum(dtype=np.float64))
        return area, volume / 6.0

    @functools.cached_property
    def _host_warp(self) -> tuple:
        """Warp CPU arrays of this host mesh (shared by the measures and the check)."""
        return host_warp_arrays(self.vertices, self.faces)

    @property
    def area_mm2(self) -> float:
        """Surface area, mm^2."""
        return self._measures[0]

    @property
    def volume_mm3(self) -> float:
        """Signed enclosed volume (divergence theorem), mm^3; positive when wound outwards."""
        return self._measures[1]

    def translated(self, offset) -> Mesh:
        """The mesh moved by ``offset`` (3,) mm, on its device too."""
        shift = np.asarray(offset, np.float32)
        moved = None
        if self.on_device is not None:
            from kernels.meshes import translate_points
            from scaffold.runtime.device import warp

            wp = warp()
            points, faces = self.on_device
            out = wp.empty_like(points)
            wp.launch(
                translate_points, dim=len(points), inputs=[points, wp.vec3(*shift.tolist())],
                outputs=[out], device=points.device,
            )  # fmt: skip
            moved = (out, faces)
        return Mesh(self.vertices + shift, self.faces, on_device=moved)

    def to_trimesh(self):
        """The same mesh as a :class:`trimesh.Trimesh` (no processing)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def weld_vertices(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indexed mesh from triangle soup: corners at the same position become one vertex.

    Positions are compared exactly (``-0.0`` equals ``0.0``), not to a tolerance: an STL file
    repeats each shared corner's coordinates bit for bit. Vertices are numbered in the order
    their first corner appears (as trimesh's ``merge_vertices`` numbers them).

    Parameters
    ----------
    corners : (F, 3, 3) float32 or float64 [mm]
        The three corners of each triangle, finite.

    Returns
    -------
    vertices : (V, 3) same dtype as ``corners`` [mm]
    faces : (F, 3) int64
        Vertex indices, in the corners' order.
    """
    points = np.ascontiguousarray(corners).reshape(-1, 3) + 0.0  # -0.0 -> +0.0
    if not len(points):
        return points, np.zeros((0, 3), np.int64)
    # one row = one opaque value of 12 (float32) or 24 (float64) bytes: a single sort
    rows = points.view(np.dtype((np.void, 3 * points.itemsize))).ravel()
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return points[first[order]], rank[inverse.ravel()].reshape(-1, 3).astype(np.int64)


def self_intersections(mesh: Mesh, *, device: str = "cpu") -> int:
    """Number of pairs of triangles of ``mesh`` that cross each other (Warp BVH query)."""
    from kernels.meshes import count_self_intersections
    from scaffold.runtime.device import warp

    wp = warp()
    points = wp.array(mesh.vertices.astype(np.float32), dtype=wp.vec3, device=device)
    indices = wp.array(mesh.faces.astype(np.int32), dtype=int, device=device)
    wmesh = wp.Mesh(points=points, indices=indices.flatten())
    count = wp.zeros(1, dtype=int, device=device)
    wp.launch(
        count_self_intersections,
        dim=len(mesh.faces),
        inputs=[wmesh.id, points, indices],
        outputs=[count],
        device=device,
    )
    return int(count.numpy()[0])


@dataclass(frozen=True)
class MeshCheck:
    """Topology of a mesh.

    Attributes
    ----------
    watertight : bool
        Every edge is shared by exactly two faces, consistently wound.
    euler_number : int
        V - E + F (2 per sphere-like body, minus 2 per handle).
    bodies : int
        Connected pieces.
    """

    watertight: bool
    euler_number: int
    bodies: int


def check_mesh(mesh: Mesh) -> MeshCheck:
    """Watertightness, Euler number and body count, from the face indices alone.

    Watertight and consistently wound means every directed edge ``(a, b)`` occurs exactly once
    and so does its reverse ``(b, a)`` (one sort of the ``3F`` edge keys, each undirected key
    tagged with its direction).
    Bodies are connected components of the edge graph (scipy). Agrees with trimesh's
    ``is_watertight``, ``euler_number`` and ``body_count`` (tested) at a fraction of the cost.
    Vertices no face uses are not counted.
    """
    if mesh.on_device is not None:
        return _check_mesh_device(*mesh.on_device)
    if 0 < len(mesh.vertices) < 2**31 and 3 * len(mesh.faces) < 2**31:
        return _check_mesh_host_warp(mesh)
    return _check_mesh_sorted(mesh)


MAX_PAIRING_DEGREE = 64
"""Most edges from one vertex for the linear check (its cost grows with the degree squared);
meshes with more (wide fans) are checked by sorting."""


def _check_mesh_sorted(mesh: Mesh) -> MeshCheck:
    """:func:`check_mesh` by one NumPy sort of the directed edge keys."""
    from concurrent.futures import ThreadPoolExecutor

    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        return MeshCheck(False, 0, 0)
    nv = len(mesh.vertices)
    used = np.zeros(nv, bool)
    used[faces.ravel()] = True
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()

    def components():
        """Bodies: union-find over the edges in one Warp CPU pass (several times SciPy's
        graph search); SciPy for meshes past int32 indices."""
        if nv < 2**31:
            from scaffold.runtime.device import warp

            wp = warp()
            flags = wp.array(used.view(np.uint8), dtype=wp.uint8, device="cpu")
            return _bodies_union_find(mesh._host_warp[1], flags)[1]
        from scipy.sparse import coo_matrix  # past int32 indices only (a 0.2-0.4 s import)
        from scipy.sparse.csgraph import connected_components

        graph = coo_matrix(
            (np.ones(2 * len(faces), dtype=np.int8), (faces[:, :2].ravel(), faces[:, 1:].ravel())),
            shape=(nv, nv),
        )
        return connected_components(graph, directed=False)[0] - int(nv - used.sum())

    def paired():
        """(watertight, undirected edges) from one sort of ``2 key(min, max) + (a > b)``:
        watertight and consistently wound exactly when the sorted keys pair up as
        ``2k, 2k + 1`` with every ``k`` once (each edge once each way)."""
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        keys = lo * nv + hi
        keys <<= 1
        keys += a > b
        keys.sort()
        even, odd = keys[0::2], keys[1::2]
        ok = len(keys) % 2 == 0 and not (even & 1).any() and np.array_equal(odd, even + 1)
        if ok and len(even) > 1:
            ok = bool((even[1:] > even[:-1]).all())
        if ok:
            return True, len(even)
        keys >>= 1
        return False, int(np.count_nonzero(keys[1:] != keys[:-1])) + 1

    # the sort and the graph search release the GIL: run them side by side
    with ThreadPoolExecutor(2) as pool:
        n_components = pool.submit(components)
        if nv < 2**30:  # 2 nv^2 fits int64
            watertight, edges = paired()
        else:
            forward = np.sort(a * nv + b)
            backward = np.sort(b * nv + a)
            unique_directed = bool(np.all(forward[1:] != forward[:-1]))
            watertight = unique_directed and bool(np.array_equal(forward, backward))
            und = np.minimum(a, b) * nv + np.maximum(a, b)
            edges = len(a) // 2 if watertight else len(np.unique(und))
        n_components = n_components.result()
    euler = int(used.sum()) - edges + len(faces)
    return MeshCheck(watertight=watertight, euler_number=euler, bodies=int(n_components))


def _edge_lists(faces, nv: int, *, undirected: bool = False):
    """The edges each vertex stores, as lists (a count, a prefix sum, a fill; Warp CPU passes):
    each directed edge ``a -> b`` as ``b`` at ``a``, or (``undirected``) each use of an edge
    ``{a, b}`` as the higher vertex at the lower. Returns (list lengths (V,) int32 ndarray,
    the vertices the faces use (V,) bool, offsets (V + 1,) and targets (3F,) Warp int
    arrays); the targets of vertex ``a`` are ``targets[offsets[a] : offsets[a + 1]]``."""
    from kernels.meshes import out_degrees, out_neighbours
    from scaffold.runtime.device import warp

    wp = warp()
    nf, low = faces.shape[0], int(undirected)
    degree = wp.zeros(nv, dtype=int, device="cpu")
    used = wp.zeros(nv, dtype=wp.uint8, device="cpu")
    wp.launch(out_degrees, dim=nf, inputs=[faces, low], outputs=[degree, used], device="cpu")
    deg = degree.numpy().copy()
    offsets = np.zeros(nv + 1, np.int32)
    np.cumsum(deg, out=offsets[1:])
    offsets = wp.array(offsets, dtype=int, device="cpu")
    targets = wp.empty(3 * nf, dtype=int, device="cpu")
    degree.zero_()
    wp.launch(
        out_neighbours, dim=nf, inputs=[faces, low, offsets, degree], outputs=[targets],
        device="cpu",
    )  # fmt: skip
    return deg, used.numpy().view(bool), offsets, targets


def _per_vertex(kernel, offsets, targets, outputs: list, counts: int) -> np.ndarray:
    """``kernel(offsets, targets, a, a, *outputs, sums)`` over the vertices in ranges over the
    cores (:func:`~scaffold.runtime.device.split_launch`), each range with its own ``counts``
    sums (the lists are read-only, and each vertex writes only its own slots of ``outputs``);
    returns the sums added up."""
    from scaffold.runtime.device import split_launch, warp

    wp = warp()
    nv = offsets.shape[0] - 1
    parts = {}

    def run(lo: int, hi: int) -> None:
        parts[lo] = wp.zeros(counts, dtype=int, device="cpu")
        wp.launch(
            kernel, dim=hi - lo, inputs=[offsets, targets, lo, lo], outputs=[*outputs, parts[lo]],
            device="cpu",
        )  # fmt: skip

    split_launch(run, nv, kernel, "cpu", most=max(1, nv // 4096))
    return sum(p.numpy() for p in parts.values())


def _check_mesh_host_warp(mesh: Mesh) -> MeshCheck:
    """:func:`check_mesh` on the host in Warp CPU passes, linear in the faces (no sort): each
    vertex's outgoing edges are gathered (:func:`_edge_lists`), then every directed edge
    ``a -> b`` must be the only one from ``a`` to ``b`` and ``b -> a`` must occur exactly
    once (vertices in ranges over the cores); the undirected edges are counted on the way.
    Bodies by union-find, beside it."""
    from concurrent.futures import ThreadPoolExecutor

    from kernels.meshes import edge_pairing
    from scaffold.runtime.device import warp

    wp = warp()
    faces = mesh._host_warp[1]
    nf, nv = faces.shape[0], len(mesh.vertices)
    if nf == 0:
        return MeshCheck(False, 0, 0)
    deg, used, offsets, targets = _edge_lists(faces, nv)
    if deg.max() > MAX_PAIRING_DEGREE:
        return _check_mesh_sorted(mesh)

    def components():
        flags = wp.array(used.view(np.uint8), dtype=wp.uint8, device="cpu")
        return _bodies_union_find(faces, flags)

    with ThreadPoolExecutor(1) as pool:
        bodies = pool.submit(components)
        bad, edges = (int(v) for v in _per_vertex(edge_pairing, offsets, targets, [], 2))
        used_vertices, n_bodies = bodies.result()
    return MeshCheck(
        watertight=bad == 0, euler_number=used_vertices - edges + nf, bodies=int(n_bodies)
    )


@dataclass(frozen=True)
class EdgeUses:
    """A mesh's undirected edges by the number of faces that use them.

    Attributes
    ----------
    edges : int
        Distinct undirected edges.
    open : (K, 2) int64
        The edges one face uses (a boundary), as vertex pairs ``(low, high)``, sorted.
    overused : int
        Edges more than two faces use.
    used : (V,) bool
        The vertices some face uses.
    """

    edges: int
    open: np.ndarray
    overused: int
    used: np.ndarray

    @property
    def used_vertices(self) -> int:
        return int(np.count_nonzero(self.used))

    def euler_number(self, faces: int) -> int:
        """V - E + F of the mesh (``faces`` faces; used vertices only)."""
        return self.used_vertices - self.edges + faces


def edge_uses(mesh: Mesh) -> EdgeUses:
    """:class:`EdgeUses` of a host mesh, whatever its winding: linear in the faces (Warp CPU
    passes over each vertex's list of the edges to higher vertices, :func:`_edge_lists`), by
    one sort of the ``3F`` undirected edge keys for meshes past int32 indices or with wide
    fans."""
    from kernels.meshes import edge_uses as edge_uses_kernel
    from scaffold.runtime.device import warp

    wp = warp()
    nf, nv = len(mesh.faces), len(mesh.vertices)
    if nf == 0:
        return EdgeUses(0, np.zeros((0, 2), np.int64), 0, np.zeros(nv, bool))
    if not (nv < 2**31 and 3 * nf < 2**31):
        return _edge_uses_sorted(mesh)
    faces = mesh._host_warp[1]
    deg, used, offsets, targets = _edge_lists(faces, nv, undirected=True)
    if deg.max() > MAX_PAIRING_DEGREE:
        return _edge_uses_sorted(mesh)
    slots = wp.zeros(3 * nf, dtype=wp.uint8, device="cpu")
    edges, over = (int(v) for v in _per_vertex(edge_uses_kernel, offsets, targets, [slots], 2))
    at = np.flatnonzero(slots.numpy())
    low = np.searchsorted(offsets.numpy(), at, side="right") - 1  # the slot's vertex
    pairs = np.stack([low, targets.numpy()[at]], 1).astype(np.int64)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return EdgeUses(edges, pairs[order], over, used)


def _edge_uses_sorted(mesh: Mesh) -> EdgeUses:
    """:func:`edge_uses` by one NumPy sort of the undirected edge keys (the reference)."""
    f = np.asarray(mesh.faces, np.int64)
    nv = len(mesh.vertices)
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    keys, counts = np.unique(np.minimum(a, b) * nv + np.maximum(a, b), return_counts=True)
    open_keys = keys[counts == 1]
    used = np.zeros(nv, bool)
    used[a] = True
    return EdgeUses(
        edges=len(keys),
        open=np.stack([open_keys // nv, open_keys % nv], 1),
        overused=int(np.count_nonzero(counts > 2)),
        used=used,
    )


def vertex_pieces(
    mesh: Mesh, used: np.ndarray | None = None, at: np.ndarray | None = None
) -> tuple[int, np.ndarray]:
    """Connected pieces of a host mesh's edge graph: (pieces, (V,) int64 each vertex's piece,
    numbered from 0 in the order of their smallest vertex, -1 where no face uses it). By
    union-find over the faces' edges in a Warp CPU pass; SciPy past int32 indices.

    Parameters
    ----------
    used : (V,) bool, optional
        The vertices the faces use, where known (:class:`EdgeUses`).
    at : (K,) int, optional
        Only these vertices' pieces are returned, (K,) int64 (the roots of these alone are
        looked up).
    """
    nv = len(mesh.vertices)
    if used is None:
        used = np.zeros(nv, bool)
        used[np.asarray(mesh.faces).ravel()] = True
    if nv >= 2**31:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        f = np.asarray(mesh.faces, np.int64)
        graph = coo_matrix(
            (np.ones(2 * len(f), np.int8), (f[:, :2].ravel(), f[:, 1:].ravel())), shape=(nv, nv)
        )
        # SciPy numbers components in the order of their smallest vertex too
        _, number = np.unique(connected_components(graph, directed=False)[1][used],
                              return_inverse=True)  # fmt: skip
        piece = np.full(nv, -1, np.int64)
        piece[used] = number
        return int(number.max(initial=-1)) + 1, piece if at is None else piece[at]
    parent = _union_find_faces(mesh._host_warp[1], nv).numpy()
    roots = np.flatnonzero(used & (parent == np.arange(nv)))  # each piece's smallest vertex
    chosen = np.arange(nv) if at is None else np.asarray(at, np.int64)
    root = parent[chosen]
    while True:  # up to the roots (a union hooks a root under a smaller one)
        up = parent[root]
        if np.array_equal(up, root):
            break
        root = up
    piece = np.searchsorted(roots, root).astype(np.int64)
    return len(roots), np.where(used[chosen], piece, -1)


def _check_mesh_device(points, faces) -> MeshCheck:
    """:func:`check_mesh` where the mesh is: Warp radix sorts of the directed edge keys,
    compared, and union-find over the edges (:mod:`kernels.components`)."""
    from kernels import components as cc
    from scaffold.runtime.device import warp

    wp = warp()
    dev = faces.device
    nf, nv = faces.shape[0], points.shape[0]
    if nf == 0:
        return MeshCheck(False, 0, 0)
    ne = 3 * nf
    forward = wp.empty(2 * ne, dtype=wp.int64, device=dev)  # radix sort needs 2n of room
    backward = wp.empty(2 * ne, dtype=wp.int64, device=dev)
    used = wp.zeros(nv, dtype=wp.uint8, device=dev)
    wp.launch(
        cc.edge_keys_kernel, dim=(nf, 3), inputs=[faces, wp.int64(nv)],
        outputs=[forward, backward, used], device=dev,
    )  # fmt: skip
    values = wp.empty(2 * ne, dtype=int, device=dev)
    wp.utils.radix_sort_pairs(forward, values, ne)
    wp.utils.radix_sort_pairs(backward, values, ne)
    bad = wp.zeros(2, dtype=int, device=dev)
    wp.launch(
        cc.compare_sorted_kernel, dim=ne, inputs=[forward, backward], outputs=[bad], device=dev
    )
    watertight = not bad.numpy().any()
    del backward
    if watertight:
        edges = ne // 2
    else:
        wp.launch(
            cc.undirected_keys_kernel, dim=(nf, 3), inputs=[faces, wp.int64(nv)],
            outputs=[forward], device=dev,
        )  # fmt: skip
        wp.utils.radix_sort_pairs(forward, values, ne)
        unique = wp.zeros(1, dtype=int, device=dev)
        wp.launch(cc.count_unique_kernel, dim=ne, inputs=[forward], outputs=[unique], device=dev)
        edges = int(unique.numpy()[0])
    del forward, values
    used_vertices, bodies = _bodies_union_find(faces, used)
    return MeshCheck(watertight=watertight, euler_number=used_vertices - edges + nf, bodies=bodies)


def host_warp_arrays(vertices: np.ndarray, faces: np.ndarray):
    """Warp CPU views of a host mesh: the float32 vertices shared, the faces as int32."""
    from scaffold.runtime.device import warp

    wp = warp()
    points = np.ascontiguousarray(vertices, dtype=np.float32)
    return (
        wp.array(points, dtype=wp.vec3, device="cpu", copy=False),
        wp.array(
            np.ascontiguousarray(faces, dtype=np.int32), dtype=wp.int32, device="cpu", copy=False
        ),
    )


def _union_find_faces(faces, nv: int):
    """(V,) Warp int parents after union-find over the edges of ``faces`` (F, 3) int32 (a Warp
    array): roots stay roots and are each piece's smallest vertex."""
    from kernels import components as cc
    from scaffold.runtime.device import warp

    wp = warp()
    dev = faces.device
    parent = wp.empty(nv, dtype=int, device=dev)
    wp.launch(cc.iota_kernel, dim=nv, outputs=[parent], device=dev)
    wp.launch(
        cc.unite_faces_kernel, dim=faces.shape[0], inputs=[faces], outputs=[parent], device=dev
    )
    return parent


def _bodies_union_find(faces, used) -> tuple[int, int]:
    """(used vertices, connected pieces among them), by union-find over the faces' edges;
    ``faces`` (F, 3) int32 and ``used`` (V,) uint8 Warp arrays on one device."""
    from kernels import components as cc
    from scaffold.runtime.device import warp

    wp = warp()
    dev = faces.device
    nv = used.shape[0]
    parent = _union_find_faces(faces, nv)
    counts = wp.zeros(2, dtype=int, device=dev)  # roots stay roots: no flatten needed
    wp.launch(cc.count_roots_kernel, dim=nv, inputs=[parent, used], outputs=[counts], device=dev)
    used_vertices, bodies = (int(v) for v in counts.numpy())
    return used_vertices, bodies


def _measures_device(points, faces) -> tuple[float, float]:
    """(area mm^2, signed volume mm^3) of a mesh on its device, float64 sums."""
    from kernels import components as cc
    from scaffold.runtime.device import warp

    wp = warp()
    sums = wp.zeros((4096, 2), dtype=wp.float64, device=faces.device)
    if faces.shape[0]:
        wp.launch(
            cc.measures_kernel, dim=faces.shape[0], inputs=[points, faces], outputs=[sums],
            device=faces.device,
        )  # fmt: skip
    area2, volume6 = sums.numpy().sum(axis=0)
    return 0.5 * float(area2), float(volume6) / 6.0
