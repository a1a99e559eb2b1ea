"""Tiled (out-of-core) generation: the grid cut into z-bricks that share one node plane.

Memory is bounded by a brick, not the part, and the result is an untiled run's:

- *Same field.* Every kernel indexes rows by integers, so a node gets bitwise the same value in
  every brick that holds it. Each brick is evaluated with one halo row below it, so the voxel
  porosity's slope at its first row is the whole grid's, and each node is counted by one brick.
- *Same level.* The level is corrected on the grid itself, brick by brick, by the loop of
  :func:`scaffold.generation.generate.settle`: each round labels the bricks, joins the labels across
  the shared planes, cleans and measures; the measured porosities (and so the levels) are an
  untiled run's up to the order of float64 sums.
- *Same cleanup.* Loose solid pieces and closed pores are face-connected components joined across
  bricks (a graph over every brick's labels); as untiled, loose pieces are made void first and
  the pores closed off from the grid's border are found in the void that leaves, so a pore
  opened by a removed piece stays open. A brick's pieces are runs along x joined by union-find
  (:func:`~scaffold.fields.islands.solid_and_void_pieces`), numbered as SciPy labels them, and
  what the decision needs of them (sizes, shared planes, border and contact flags) is read from
  the runs; the porosity regions are counted in the pass that counts the porosity.
- *Same triangles.* Each cube belongs to one brick and the mesher turns index units into mm in one
  place, so vertices on a shared plane get bitwise the same coordinates and brick meshes weld
  into one watertight surface; off the planes a mesher interpolates in the brick's local index
  (one float32 ulp). :class:`MeshStitch` measures the joined surface as it streams (vertices,
  bodies, Euler number, area, volume), so the tiled report holds what an untiled one does; a
  brick's edges are counted from per-vertex lists, not sorted, and only its open edges (the
  seams) get sorted keys. On one device the next brick is meshed while one is stitched.

Bricks can run on several devices at once (one worker thread per device), or as tasks on a Dask
cluster; either way they are consumed in order, so the output file is the same.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.geometry.mesh import Mesh

MAX_GRID_NODES = 2**35
"""Largest grid generated (about 3250^3 nodes, 4 x 10^10 triangles' worth of STL at most)."""

BYTES_PER_NODE_TILED = 40
"""Peak bytes per node of a brick in flight (field, host copy, labels, masks, mesher scratch)."""


@dataclass(frozen=True)
class Brick:
    """Grid rows ``z0 .. z1`` inclusive; row ``z1`` is shared with the next brick.

    The brick's field is evaluated from row ``z0 - halo`` (one halo row below all but the first
    brick). It counts rows ``z0 .. z1 - 1`` (the last brick ``z0 .. z1``) and meshes the cubes
    between rows ``z0`` and ``z1``.
    """

    index: int
    z0: int
    z1: int
    last: bool = False

    @property
    def rows(self) -> int:
        """Node rows meshed by the brick."""
        return self.z1 - self.z0 + 1

    @property
    def halo(self) -> int:
        """Rows evaluated below ``z0`` (1, or 0 for the first brick)."""
        return 1 if self.z0 > 0 else 0

    @property
    def e0(self) -> int:
        """Grid row of the brick's first evaluated row."""
        return self.z0 - self.halo

    @property
    def owned(self) -> int:
        """Rows counted by this brick (from ``z0``): the shared top plane is the next brick's."""
        return self.rows if self.last else self.rows - 1


def plan_bricks(grid: Grid, *, max_memory: float, workers: int = 1) -> list[Brick]:
    """Bricks so that ``workers`` of them in flight fit ``max_memory`` bytes.

    Raises ``ValueError`` if not even three node rows (two and a halo row) fit.
    """
    nz, ny, nx = grid.shape
    if grid.nodes > MAX_GRID_NODES:
        raise ValueError(
            f"a grid of {nx} x {ny} x {nz} nodes is more than this tool generates "
            f"({MAX_GRID_NODES:.2e} nodes at most): use a coarser --voxel or smaller --grid"
        )
    per_row = ny * nx * BYTES_PER_NODE_TILED
    rows = int(max_memory // (per_row * max(1, workers)))
    if rows < 3:
        raise ValueError(
            f"--max-memory {max_memory / 1e9:.2f} GB is too small: one brick of two "
            f"{nx} x {ny} node rows and its halo row needs {3 * per_row / 1e9:.2f} GB"
        )
    step = rows - 2  # rows - 1 meshed rows and the halo row
    bricks, z0 = [], 0
    while z0 < nz - 1:
        z1 = min(z0 + step, nz - 1)
        bricks.append(Brick(len(bricks), z0, z1, last=z1 == nz - 1))
        z0 = z1
    return bricks


def _pieces(host: np.ndarray, threads: int | None = None):
    """(solid, void) :class:`~scaffold.fields.islands.PhasePieces` of a brick's host field:
    6-connected pieces as runs along x, numbered as SciPy's ``ndimage.label`` numbers them."""
    from scaffold.fields.islands import solid_and_void_pieces

    return solid_and_void_pieces(host, threads=threads)


class FieldBuffers:
    """Host arrays for bricks' fields: a task done with its field hands the array back and the
    next brick of that shape is evaluated into it, so a run does not take (and fault in) fresh
    pages for every brick. Shared by the threads of one run; keeps ``most`` arrays."""

    def __init__(self, most: int = 2):
        import threading

        self._free: list = []
        self._most = most
        self._lock = threading.Lock()

    def take(self, shape: tuple, device: str):
        """A float32 Warp array of ``shape`` on ``device``: one handed back, or a new one."""
        from scaffold.runtime.device import warp

        with self._lock:
            for n, a in enumerate(self._free):
                if a.shape == tuple(shape) and str(a.device) == str(device):
                    return self._free.pop(n)
        return warp().empty(shape, dtype=float, device=device)

    def give(self, array) -> None:
        """Hand ``array`` back (nothing may use it afterwards); the oldest one kept is let go
        past ``most`` (the first brick's, of another shape, goes first)."""
        with self._lock:
            self._free.append(array)
            del self._free[: -self._most]


def _brick_field(builder, brick: Brick, device: str, buffers: FieldBuffers | None = None):
    from scaffold.runtime.device import warp

    shape = (brick.rows + brick.halo, *builder.grid.shape[1:])
    if buffers is not None and str(device).startswith("cpu"):
        out = buffers.take(shape, device)
    else:
        out = warp().empty(shape, dtype=float, device=device)
    return builder.evaluate(device, out=out, z0=brick.e0)


def _hand_back(buffers: FieldBuffers | None, field, device: str) -> None:
    if buffers is not None and str(device).startswith("cpu"):
        buffers.give(field)


def _brick_counts(builder, field, brick: Brick, region_size=None):
    """The builder's additive counts of the rows the brick owns (its halo gives the slope), and
    their volumes per porosity region of ``region_size`` mm (None: not counted)."""
    rows = dict(z0=brick.z0, row0=brick.halo, rows=brick.owned)
    if region_size is None:
        return builder.counts(field, **rows), None
    return builder.counts_and_regions(field, region_size, **rows)


@dataclass(frozen=True)
class BrickLabels:
    """First-pass summary of one brick: its counts before cleanup and its labels' ties.

    Labels are SciPy's face-connected components of the brick's solid (``field <= 0``) and void,
    over its evaluated rows (halo included), numbered as ``ndimage.label`` numbers them but
    found as runs along x (:func:`~scaffold.fields.islands.phase_pieces`); arrays over labels
    are indexed ``label - 1``.

    Attributes
    ----------
    counts : ndarray
        The builder's counts (:meth:`~scaffold.generation.generate.UniformBuilder.counts`) of the
        raw field.
    solid_sizes, void_sizes : (n,) int64
        Nodes per label in the rows the brick owns (so each node is counted once).
    solid_bottom, solid_top, void_bottom, void_top : (k, ny, nx) int32
        Labels on the rows shared with the brick below (the halo row and ``z0``) and above
        (``z1 - 1`` and ``z1``). Both rows are joined: a piece of the halo row that leaves it
        only downwards is tied to the brick below through the halo row itself.
    void_outside : (nv,) bool
        Void labels on the grid's border (the outside).
    solid_outside : (ns,) bool
        Solid labels on the grid's border or face-adjacent to an outside void label: made void,
        such a piece joins the outside.
    pairs : (K, 2) int64
        Distinct face-adjacent (solid label, void label) pairs, for the void labels not on the
        border (the ties a removed piece makes between pores).
    regions : (R, 3) float64, optional
        Per porosity region ``[domain, solid, target x domain]`` volumes (voxels) of the raw
        field's owned rows, from the pass that counts them.
    """

    counts: np.ndarray
    solid_sizes: np.ndarray | None = None
    void_sizes: np.ndarray | None = None
    solid_bottom: np.ndarray | None = None
    solid_top: np.ndarray | None = None
    void_bottom: np.ndarray | None = None
    void_top: np.ndarray | None = None
    void_outside: np.ndarray | None = None
    solid_outside: np.ndarray | None = None
    pairs: np.ndarray | None = None
    regions: np.ndarray | None = None


def _on_border(pieces, labels: np.ndarray, n: int, shape, brick: Brick) -> np.ndarray:
    """(n,) bool: labels on the grid's border (x and y faces; z faces of the end bricks)."""
    flags = np.zeros(n + 1, bool)
    flags[labels[pieces.on_border(shape[2], front=brick.z0 == 0, back=brick.last)]] = True
    return flags[1:]


def summarize_labels(solid, void, shape, brick: Brick, counts, regions=None) -> BrickLabels:
    """:class:`BrickLabels` of a brick's solid and void pieces (:class:`~scaffold.fields.islands.
    PhasePieces` over its evaluated rows, ``shape`` (z, y, x) nodes): SciPy's labels, found
    from the runs (contacts between pieces by :func:`~scaffold.fields.islands.piece_contacts`)."""
    from scaffold.fields.islands import piece_contacts

    nz, _, nx = shape
    s_labels, v_labels = solid.labels(), void.labels()
    ns, nv = int(s_labels.max(initial=0)), int(v_labels.max(initial=0))
    void_outside = _on_border(void, v_labels, nv, shape, brick)
    near_runs, pairs = piece_contacts(solid, void, void_outside[v_labels - 1])
    near = np.zeros(ns + 1, bool)
    near[s_labels[near_runs]] = True
    own0, own1 = brick.halo, brick.halo + brick.owned

    def sizes(pieces, labels, n):
        """Nodes per label in the owned rows (a contiguous range of runs)."""
        r0 = pieces.first[own0, 0]
        r1 = pieces.first[own1, 0] if own1 < nz else len(labels)
        lengths = pieces.lengths[r0:r1]
        return np.bincount(labels[r0:r1], weights=lengths, minlength=n + 1)[1:].astype(np.int64)

    return BrickLabels(
        counts=counts,
        solid_sizes=sizes(solid, s_labels, ns),
        void_sizes=sizes(void, v_labels, nv),
        solid_bottom=solid.label_rows(s_labels, 0, brick.halo + 1, nx),
        solid_top=solid.label_rows(s_labels, nz - 2, nz, nx),
        void_bottom=void.label_rows(v_labels, 0, brick.halo + 1, nx),
        void_top=void.label_rows(v_labels, nz - 2, nz, nx),
        void_outside=void_outside,
        solid_outside=_on_border(solid, s_labels, ns, shape, brick) | near[1:],
        pairs=pairs,
        regions=regions,
    )


def label_brick(
    builder,
    brick: Brick,
    device: str,
    *,
    labels: bool = True,
    region_size=None,
    buffers: FieldBuffers | None = None,
) -> BrickLabels:
    """First pass over one brick: field, counts before cleanup (and volumes per porosity
    region of ``region_size`` mm), and (``labels``) its labels."""
    field = _brick_field(builder, brick, device, buffers)
    counts, regions = _brick_counts(builder, field, brick, region_size)
    summary = BrickLabels(counts, regions=regions)
    if labels:
        host = field.numpy()
        summary = summarize_labels(*_pieces(host), host.shape, brick, counts, regions)
    _hand_back(buffers, field, device)
    return summary


@dataclass(frozen=True)
class Flips:
    """Which of one brick's labels the cleanup flips (bool over labels ``1..n``)."""

    remove: np.ndarray
    """Solid labels made void (loose pieces)."""
    refill: np.ndarray
    """Solid labels made void and then solid again (a loose piece inside a closed pore)."""
    fill: np.ndarray
    """Void labels made solid (closed pores)."""

    @property
    def any(self) -> bool:
        return bool(self.remove.any() or self.refill.any() or self.fill.any())


@dataclass(frozen=True)
class Cleanup:
    """The cleanup of the whole grid, decided from every brick's labels.

    Attributes
    ----------
    flips : list of Flips
        Per brick.
    count : int
        Loose solid pieces.
    loose_nodes : int
    cavities : int
        Closed pores (after the loose pieces are made void, as untiled).
    cavity_nodes : int
    removed : bool
        Whether the flips are applied (False: only counted, ``keep_islands``).
    """

    flips: list
    count: int
    loose_nodes: int
    cavities: int
    cavity_nodes: int
    removed: bool


def _components(n: int, edges: list) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` nodes joined by ``edges`` (list of (K, 2) int arrays):
    (count, (n,) int64 each node's component, numbered in the order of their smallest node,
    as SciPy's ``connected_components`` numbers them), by union-find in one Warp CPU pass."""
    from kernels import components as cc
    from scaffold.runtime.device import warp

    wp = warp()
    if n == 0:
        return 0, np.zeros(0, np.int64)
    e = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    if n >= 2**31:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        graph = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(n, n))
        return connected_components(graph, directed=False)
    parent = wp.empty(n, dtype=int, device="cpu")
    wp.launch(cc.iota_kernel, dim=n, outputs=[parent], device="cpu")
    if len(e):
        pairs = wp.array(np.ascontiguousarray(e, dtype=np.int32), dtype=int, device="cpu")
        wp.launch(cc.unite_edges_kernel, dim=len(e), inputs=[pairs], outputs=[parent], device="cpu")
    wp.launch(cc.flatten_kernel, dim=n, outputs=[parent], device="cpu")
    root = parent.numpy()
    first = root == np.arange(n)  # a component's root is its smallest node
    number = np.cumsum(first) - 1
    return int(number[-1]) + 1, number[root]


def _plane_edges(upper: np.ndarray, ub: int, lower: np.ndarray, lb: int, ln: int) -> np.ndarray:
    """Label pairs meeting on shared rows (``upper``'s top, ``lower``'s bottom, whose labels
    go up to ``ln``) as global indices: label ``l`` (from 1) of a brick whose labels start at
    index ``base`` is ``base + l - 1``."""
    from scaffold.fields.islands import unique_pairs

    both = (upper > 0) & (lower > 0)
    return unique_pairs(upper[both], lower[both], ln) + np.array([ub - 1, lb - 1])


class LabelJoin:
    """The bricks' labels joined across the rows they share, fed brick by brick in order.

    Only the previous brick's shared rows are held, so the labels' memory is a brick's, not
    the part's; :meth:`cleanup` decides once every brick is in.
    """

    def __init__(self):
        self.kept: list[BrickLabels] = []
        self.s_edges: list[np.ndarray] = []
        self.v_edges: list[np.ndarray] = []
        self.ns = self.nv = 0
        self._prev = None

    def add(self, r: BrickLabels) -> None:
        """Join one brick's labels (the next in order) to the previous brick's."""
        ns, nv = len(r.solid_sizes), len(r.void_sizes)
        if self._prev is not None:
            p, ps, pv = self._prev
            rows = min(len(p.solid_top), len(r.solid_bottom))
            up, lo = slice(len(p.solid_top) - rows, None), slice(None, rows)
            self.s_edges.append(_plane_edges(p.solid_top[up], ps, r.solid_bottom[lo], self.ns, ns))
            self.v_edges.append(_plane_edges(p.void_top[up], pv, r.void_bottom[lo], self.nv, nv))
        self._prev = (r, self.ns, self.nv)
        self.kept.append(
            BrickLabels(
                counts=r.counts,
                solid_sizes=r.solid_sizes,
                void_sizes=r.void_sizes,
                void_outside=r.void_outside,
                solid_outside=r.solid_outside,
                pairs=r.pairs,
            )
        )
        self.ns += ns
        self.nv += nv

    def cleanup(self, *, keep: bool = False) -> Cleanup:
        """Decide as :func:`scaffold.fields.islands.remove_islands` does on the whole grid: solid
        not in the largest solid piece is loose; then, in the void with the loose pieces made void,
        pieces not on the grid's border are closed pores (none where there is only one void
        piece)."""
        self._prev = None
        return _decide(self.kept, self.s_edges, self.v_edges, keep=keep)


def _decide(results: list[BrickLabels], s_edges, v_edges, *, keep: bool) -> Cleanup:
    ns = [len(r.solid_sizes) for r in results]
    nv = [len(r.void_sizes) for r in results]
    sb = np.concatenate([[0], np.cumsum(ns)]).astype(np.int64)
    vb = np.concatenate([[0], np.cumsum(nv)]).astype(np.int64)
    NS, NV = int(sb[-1]), int(vb[-1])
    solid_sizes = np.concatenate([r.solid_sizes for r in results]).astype(np.int64)
    void_sizes = np.concatenate([r.void_sizes for r in results]).astype(np.int64)
    pieces, s_comp = _components(NS, s_edges)
    removed = np.zeros(NS, bool)
    count = loose = 0
    if pieces > 1:
        sizes = np.bincount(s_comp, weights=solid_sizes, minlength=pieces).astype(np.int64)
        main = int(np.argmax(sizes))
        removed = s_comp != main
        count, loose = pieces - 1, int(sizes.sum() - sizes[main])
    if keep:  # counted only: the pores are those of the field as it is
        removed = np.zeros(NS, bool)
    # the void with the loose pieces made void: void labels, then solid labels from NV on
    edges = list(v_edges)
    if removed.any():
        edges += [e + NV for e in s_edges]
        for i, r in enumerate(results):
            p = r.pairs + np.array([sb[i] - 1, vb[i] - 1])
            p = p[removed[p[:, 0]]]
            edges.append(np.stack([p[:, 1], p[:, 0] + NV], 1))
    _, comp = _components(NV + NS, edges)
    member = np.concatenate([np.ones(NV, bool), removed])
    outside_node = np.concatenate(
        [np.concatenate([r.void_outside for r in results])]
        + [np.concatenate([r.solid_outside for r in results]) & removed]
    )
    outside = np.zeros(NV + NS, bool)
    outside[comp[outside_node]] = True
    void_pieces = np.unique(comp[member])
    enclosed = np.zeros(NV + NS, bool)
    if len(void_pieces) > 1:
        enclosed[void_pieces] = ~outside[void_pieces]
    node_enclosed = enclosed[comp] & member
    sizes = np.concatenate([void_sizes, solid_sizes])
    cavities = int(enclosed.sum())
    cavity_nodes = int(sizes[node_enclosed].sum())
    flips = []
    for i in range(len(results)):
        s = slice(sb[i], sb[i + 1])
        v_enc = node_enclosed[vb[i] : vb[i + 1]]
        s_enc = node_enclosed[NV + sb[i] : NV + sb[i + 1]]
        if keep:
            none_s, none_v = np.zeros(ns[i], bool), np.zeros(nv[i], bool)
            flips.append(Flips(none_s, none_s, none_v))
        else:
            flips.append(Flips(removed[s] & ~s_enc, removed[s] & s_enc, v_enc))
    return Cleanup(flips, count, loose, cavities, cavity_nodes, not keep)


def apply_flips(host: np.ndarray, solid, void, flips: Flips) -> bool:
    """Flip a brick's field in place as untiled cleanup does (``solid``, ``void``: its
    :class:`~scaffold.fields.islands.PhasePieces` before any flip); whether anything changed."""
    from scaffold.fields.islands import set_runs

    if not flips.any:
        return False
    for pieces, flip, sign in (
        (solid, flips.remove, 1.0),
        (solid, flips.refill, -1.0),
        (void, flips.fill, -1.0),
    ):
        if flip.any():
            set_runs(host, pieces, flip[pieces.labels() - 1], sign)
    return True


def _cleaned_field(builder, brick: Brick, device: str, flips: Flips | None, buffers=None):
    """A brick's field with the cleanup applied: (field on the device, host copy, its pieces
    before the cleanup where they were needed: ``flips`` None (only counted) or any flip)."""
    from scaffold.runtime.device import warp

    wp = warp()
    field = _brick_field(builder, brick, device, buffers)
    host = field.numpy()
    pieces = None
    if flips is None or flips.any:
        pieces = _pieces(host)
    if flips is not None and flips.any:
        apply_flips(host, *pieces, flips)
        if not str(field.device).startswith("cpu"):
            field = wp.array(host, dtype=float, device=field.device)
    return field, host, pieces


def count_brick(
    builder, brick: Brick, device: str, flips: Flips, region_size=None, *, buffers=None
):
    """One brick's counts after the cleanup, and its volumes per porosity region (None
    without ``region_size``)."""
    field, _, _ = _cleaned_field(builder, brick, device, flips, buffers)
    counts = _brick_counts(builder, field, brick, region_size)
    _hand_back(buffers, field, device)
    return counts


def _level_task(brick: Brick, extra, *, builder, device: str, levels, buffers=None):
    """Level-search task: one brick's owned volumes at several levels, from the field's two
    terms (:meth:`~scaffold.generation.generate.UniformBuilder.level_counts`)."""
    terms = builder.terms(device, rows=brick.rows + brick.halo, z0=brick.e0)
    return builder.level_counts(terms, levels, row0=brick.halo, rows=brick.owned)


def _label_task(
    brick: Brick, extra, *, builder, device: str, labels: bool, region_size, buffers=None
):
    """First-pass task (module level, so Dask can ship it)."""
    return label_brick(
        builder, brick, device, labels=labels, region_size=region_size, buffers=buffers
    )


def _count_task(brick: Brick, flips, *, builder, device: str, region_size, buffers=None):
    """Recount task: one brick's counts (and region volumes) after the cleanup."""
    return count_brick(builder, brick, device, flips, region_size, buffers=buffers)


def _mesh_task(brick: Brick, flips, *, builder, device: str, mesher, region_size, buffers=None):
    """Last-pass task: clean and mesh one brick."""
    return mesh_brick(
        builder, brick, device, flips, mesher=mesher, region_size=region_size, buffers=buffers
    )


@dataclass(frozen=True)
class BrickResult:
    """One brick's mesh (grid frame, mm) and measures (rows shared with the next brick are not
    counted)."""

    brick: Brick
    mesh: Mesh
    regions: np.ndarray | None = None
    """Per porosity region ``[domain, solid, target x domain]`` volumes (voxels), to be added
    up over the bricks (:meth:`scaffold.fields.solid.RegionPorosity.from_sums`)."""
    labels: BrickLabels | None = None
    """The brick's labels, where the islands are only counted (``keep_islands``)."""


def mesh_brick(
    builder,
    brick: Brick,
    device: str,
    flips: Flips | None,
    *,
    mesher: str | None = None,
    region_size=None,
    buffers: FieldBuffers | None = None,
) -> BrickResult:
    """Last pass for one brick: field, cleanup (``flips``; None: islands kept and their labels
    returned), per-region counts (when ``region_size`` is given, mm), marching cubes."""
    from scaffold.fields.solid import region_sums
    from scaffold.geometry.mesh import Mesh
    from scaffold.meshing.marching_cubes import marching_cubes

    field, host, pieces = _cleaned_field(builder, brick, device, flips, buffers)
    regions = None
    if region_size is not None:
        regions = region_sums(
            field, builder.domain, builder.grid, builder.target, region_size, z0=brick.z0,
            row0=brick.halo, rows=brick.owned,
        )[0]  # fmt: skip
    labels = None
    if flips is None:
        labels = summarize_labels(*pieces, host.shape, brick, None)
    del pieces
    core = host[brick.halo :]
    on_device = mesher in ("warp", "fused")
    mesh = marching_cubes(
        field[brick.halo :] if on_device and brick.halo else (field if on_device else core),
        builder.grid,
        backend=mesher,
        z0=brick.z0,
        host=core,
    )
    del core, host
    _hand_back(buffers, field, device)
    # host arrays only: a brick's result may cross processes (Dask) and frees the GPU's copy;
    # the faces as the mesher made them (the fused mesher's int32 go to Warp and the STL
    # writer without a copy)
    return BrickResult(brick, Mesh(mesh.vertices, np.asarray(mesh.faces)), regions, labels)


def iter_tiled(
    lattice: Lattice,
    domain: Domain,
    grid: Grid,
    *,
    device: str = "cpu",
    devices: list[str] | None = None,
    max_memory: float = 2e9,
    keep_islands: bool = False,
    mesher: str | None = None,
    region_size=None,
    correct_regions: bool = False,
    client=None,
    progress: Callable[[int, int], None] | None = None,
) -> Iterator[BrickResult | dict]:
    """Generate brick by brick; yields each :class:`BrickResult` in order, then a summary dict.

    The level is corrected on the grid itself, brick by brick, exactly as
    :func:`scaffold.generation.generate.generate` corrects it on the whole grid, so the bricks hold
    an untiled run's triangles.

    Parameters
    ----------
    devices : list of str, optional
        Run bricks on several devices at once (one worker each), e.g. every CUDA device.
    max_memory : float [bytes]
        Budget for one brick in flight (each device / worker holds one; on one device the mesh
        pass meshes a brick while the caller holds the mesh before it).
    keep_islands : bool
        Keep loose solid pieces and closed pores (they are still counted).
    region_size : float or (3,) float [mm], optional
        Regions of the summary's ``regions`` (default: ``default_region_size``).
    correct_regions : bool
        Correct each region's porosity (graded designs), as untiled.
    client : dask.distributed.Client, optional
        Run bricks as tasks on this Dask cluster (CPU workers) instead.
    progress : callable(done, total), optional
        Called as each brick's mesh is done.
    """
    from concurrent.futures import ThreadPoolExecutor

    from scaffold.fields.solid import RegionPorosity, region_grid
    from scaffold.generation.generate import (
        check_cell_fits,
        check_porosity_met,
        check_region_size,
        check_resolution,
        default_region_size,
        make_builder,
    )
    from scaffold.runtime.device import resolve_device

    check_cell_fits(lattice, domain)
    check_resolution(lattice, grid)
    region_size = check_region_size(region_size) or default_region_size(lattice, domain)
    region_size, region_counts = region_grid(domain, region_size)
    devs = [resolve_device(d) for d in (devices or [device])]
    # the brick plan depends on the budget alone, never on how many workers run it, so every
    # device count (or a Dask cluster) writes the same file; each worker holds one brick
    bricks = plan_bricks(grid, max_memory=max_memory)
    t0 = time.perf_counter()
    builder = make_builder(
        lattice, domain, grid, region_size=region_size, correct_regions=correct_regions
    )
    t_calibrate = time.perf_counter() - t0
    pool = ThreadPoolExecutor(len(devs)) if client is None and len(devs) > 1 else None
    buffers = FieldBuffers(most=len(devs))  # one field in flight per worker

    def run(fn, chosen, extras, *, ahead: bool = False, **kwargs):
        """``fn(brick, extra, builder=, device=, **kwargs)`` over ``chosen``, results in order;
        on one device, ``ahead`` works out the next result while the caller uses this one."""
        if client is not None:
            shared = client.scatter(builder, broadcast=True, hash=False)
            futures = client.map(
                fn, chosen, extras, builder=shared, device="cpu", pure=False, **kwargs
            )

            def results(held=shared):  # the scattered builder lives until every result is in
                yield from (f.result() for f in futures)

            return results()

        def call(pair):
            b, extra = pair
            device = devs[b.index % len(devs)]
            return fn(b, extra, builder=builder, device=device, buffers=buffers, **kwargs)

        pairs = list(zip(chosen, extras, strict=True))
        if pool is not None:
            return pool.map(call, pairs)
        return _one_ahead(call, pairs) if ahead else map(call, pairs)

    try:
        t1 = time.perf_counter()
        achieved, iterations, cleanup, brick_regions = settle_tiled(
            builder,
            bricks,
            run,
            keep_islands=keep_islands,
            correct_regions=correct_regions,
            region_size=region_size,
        )
        t_settle = time.perf_counter() - t1
        if achieved >= 1.0:
            raise ValueError("the design has no solid inside the domain; make the domain larger")
        check_porosity_met(builder, achieved, iterations)
        regions = 0.0
        kept = LabelJoin()
        t2 = time.perf_counter()
        flips = [None] * len(bricks) if cleanup is None else cleanup.flips
        # the caller stitches and writes each mesh while the next brick is meshed; the region
        # volumes are the last settle round's (the same fields, counted in the same pass)
        tasks = run(_mesh_task, bricks, flips, ahead=True, mesher=mesher, region_size=None)
        for done, result in enumerate(tasks, start=1):
            brick_volumes = brick_regions[result.brick.index]
            regions = regions + brick_volumes
            if result.labels is not None:
                kept.add(result.labels)
            if progress is not None:
                progress(done, len(bricks))
            yield BrickResult(result.brick, result.mesh, brick_volumes)
        if cleanup is None:
            cleanup = kept.cleanup(keep=True)
        del kept
    finally:
        if pool is not None:
            pool.shutdown()
    cell = grid.voxel**3
    yield {
        "bricks": len(bricks),
        "brick_rows": bricks[0].rows if bricks else 0,
        "devices": devs if client is None else [f"dask:{len(client.scheduler_info()['workers'])}"],
        "describe": builder.describe(),
        "level_corrections": iterations,
        "porosity_target": builder.target_mean,
        "porosity_voxel": achieved,
        "regions": RegionPorosity.from_sums(np.asarray(regions), region_size, region_counts),
        "islands": {
            "count": cleanup.count,
            "volume_mm3": cleanup.loose_nodes * cell,
            "removed": cleanup.removed,
            "cavities": cleanup.cavities,
            "cavity_volume_mm3": cleanup.cavity_nodes * cell,
        },
        "timings_s": {
            "calibrate": t_calibrate,
            "settle": t_settle,
            "mesh_pass": time.perf_counter() - t2,
        },
    }


def _one_ahead(fn, items: list) -> Iterator:
    """``fn`` over ``items`` in order, each result worked out in a thread while the caller
    uses the previous one (two in flight at most)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as worker:
        pending = worker.submit(fn, items[0]) if items else None
        for item in items[1:]:
            done = pending.result()
            pending = worker.submit(fn, item)
            yield done
            del done
        if pending is not None:
            yield pending.result()


def settle_tiled(
    builder,
    bricks: list[Brick],
    run,
    *,
    keep_islands: bool,
    correct_regions: bool,
    region_size=None,
):
    """:func:`scaffold.generation.generate.settle` brick by brick: each round labels every brick,
    decides the cleanup over the whole grid, recounts the bricks it changes and corrects the level
    (a uniform design's first correction solved from passes over the bricks' field terms, as
    untiled).

    ``run(fn, bricks, extras, **kwargs)`` maps a task over bricks in order (threads, devices or
    Dask). Returns (achieved porosity, level corrections, the final :class:`Cleanup`, or None
    where islands are kept: they are counted in the mesh pass; and each brick's volumes per
    porosity region of ``region_size`` mm in the final round, counted in the same pass as the
    porosity: the mesh pass's field is that round's, cleaned).
    """
    from scaffold.generation.generate import (
        MAX_LEVEL_CORRECTIONS,
        POROSITY_TOLERANCE,
        REGION_TOLERANCE,
    )
    from scaffold.generation.generate import _region_error as region_error

    iterations = 0
    none = [None] * len(bricks)

    def counts_at(levels):
        total = 0.0
        for c in run(_level_task, bricks, none, levels=levels):
            total = total + c
        return total

    while True:
        join = LabelJoin()
        counts, regions = [], []
        labelled = run(_label_task, bricks, none, labels=not keep_islands, region_size=region_size)
        for r in labelled:
            counts.append(r.counts)
            regions.append(r.regions)
            if not keep_islands:
                join.add(r)
        cleanup = None
        if not keep_islands:
            cleanup = join.cleanup()
            del join
            dirty = [b for b in bricks if cleanup.flips[b.index].any]
            recounted = run(
                _count_task, dirty, [cleanup.flips[b.index] for b in dirty],
                region_size=region_size,
            )  # fmt: skip
            for b, (c, v) in zip(dirty, recounted, strict=True):
                counts[b.index], regions[b.index] = c, v
        total = counts[0]
        for c in counts[1:]:
            total = total + c
        achieved = builder.achieved(total)
        converged = abs(achieved - builder.target_mean) <= POROSITY_TOLERANCE and not (
            correct_regions and region_error(builder) > REGION_TOLERANCE
        )
        if converged or iterations == MAX_LEVEL_CORRECTIONS:
            return achieved, iterations, cleanup, regions
        if hasattr(builder, "solve_level") and not builder.level_passes:
            builder.solve_level(counts_at)  # uniform: as untiled, from the bricks' terms
        else:
            builder.step(achieved, builder.regions if correct_regions else None)
        iterations += 1


class MeshStitch:
    """The brick meshes of a tiled run measured as one surface, brick by brick, in order.

    Shared-plane vertices are bitwise equal in the two bricks that hold them: they are counted
    once, and they join the bricks' connected pieces into bodies. The Euler number adds up over
    bricks (the seams are closed curves, whose V - E is 0).

    Parameters
    ----------
    grid : Grid
    origin : (3,) float [mm]
        Where the meshes are moved to (the domain's origin), as untiled.
    """

    def __init__(self, grid: Grid, origin=(0.0, 0.0, 0.0)):
        self.grid, self.origin = grid, tuple(origin)
        self.triangles = self.vertices = self.euler = 0
        self.area = self.volume = 0.0
        self.closed = True
        self._prev_top = None
        self._prev_keys = None
        self._prev_comp = None
        self._pieces = 0
        self._joins: list[np.ndarray] = []

    def _z(self, row: int) -> np.float32:
        return np.float32(row * self.grid.voxel + self.grid.origin[2])

    def add(self, result: BrickResult) -> Mesh:
        """Measure one brick's mesh (the next in order); returns it moved to ``origin``."""
        from scaffold.geometry.mesh import edge_uses, vertex_pieces

        mesh, b = result.mesh, result.brick
        uses = edge_uses(mesh)
        seams = _seams(mesh, uses, self._z(b.z0), self._z(b.z1))
        if self._prev_top is not None and not np.array_equal(self._prev_top, seams.bottom):
            self.closed = False
        if seams.stray or seams.overused:
            self.closed = False
        self._prev_top = seams.top
        self.euler += seams.euler
        self.triangles += len(mesh.faces)
        # bodies: the brick's pieces, joined to the previous brick's through the bottom plane
        used = uses.used
        z = mesh.vertices[:, 2]
        keys = _vertex_keys(mesh.vertices)
        bottom = np.flatnonzero(used & (z == self._z(b.z0))) if b.z0 > 0 else np.zeros(0, int)
        top = np.flatnonzero(used & (z == self._z(b.z1)))
        pieces, piece = vertex_pieces(mesh, used, at=np.concatenate([bottom, top]))
        piece += self._pieces
        piece_bottom, piece_top = piece[: len(bottom)], piece[len(bottom) :]
        self._pieces += pieces
        self.vertices += int(len(mesh.vertices)) - len(bottom)
        if len(bottom):
            if self._prev_keys is None:
                self.closed = False
            else:
                at = np.searchsorted(self._prev_keys, keys[bottom])
                at = np.minimum(at, len(self._prev_keys) - 1)
                hit = self._prev_keys[at] == keys[bottom]
                if not hit.all():
                    self.closed = False
                self._joins.append(np.stack([self._prev_comp[at[hit]], piece_bottom[hit]], 1))
        order = np.argsort(keys[top], kind="stable")
        self._prev_keys, self._prev_comp = keys[top][order], piece_top[order]
        if any(self.origin):
            mesh = mesh.translated(self.origin)
        self.area += mesh.area_mm2
        self.volume += mesh.volume_mm3
        return mesh

    @property
    def watertight(self) -> bool:
        """Every seam closed and no open edge elsewhere (nor on the last brick's top)."""
        return self.closed and (self._prev_top is None or len(self._prev_top) == 0)

    @property
    def bodies(self) -> int:
        """Connected pieces of the joined surface."""
        return _components(self._pieces, self._joins)[0] if self._pieces else 0


def tiled_report(
    summary: dict, stitch: MeshStitch, lattice: Lattice, domain: Domain, grid: Grid, *, mesher
) -> dict:
    """The report of a tiled run: an untiled report's keys (same values, up to float
    rounding), and ``tiled`` (bricks, rows per brick, devices)."""
    from scaffold.generation.generate import _versions, design_report, region_report
    from scaffold.meshing.marching_cubes import default_mesher

    devices = summary["devices"]
    bodies = stitch.bodies
    return {
        **design_report(lattice, domain, grid),
        "tiled": {
            "bricks": summary["bricks"],
            "brick_rows": summary["brick_rows"],
            "devices": devices,
        },
        "porosity_target": summary["porosity_target"],
        "porosity_voxel": summary["porosity_voxel"],
        "porosity_mesh": 1.0 - stitch.volume / domain.volume_mm3,
        **summary["describe"],
        "level_corrections": summary["level_corrections"],
        **region_report(summary["regions"]),
        "watertight": stitch.watertight,
        "triangles": stitch.triangles,
        "vertices": stitch.vertices,
        "surface_area_mm2": stitch.area,
        "solid_volume_mm3": stitch.volume,
        "domain_volume_mm3": domain.volume_mm3,
        "euler_number": stitch.euler,
        "genus": (2 * bodies - stitch.euler) // 2,
        "bodies": bodies,
        "islands": summary["islands"],
        "device": ",".join(devices),
        "mesher": mesher or default_mesher("cpu" if devices[0].startswith("dask") else devices[0]),
        "timings_s": summary["timings_s"],
        "versions": _versions(),
    }


def _vertex_keys(vertices: np.ndarray) -> np.ndarray:
    """Sortable byte keys of float32 vertex coordinates (bitwise-equal vertices, equal keys)."""
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    return v.view(np.dtype((np.void, 12))).ravel()


@dataclass(frozen=True)
class Seams:
    """Open edges of a brick's mesh: those on its bottom and top planes, and any elsewhere."""

    bottom: np.ndarray
    top: np.ndarray
    stray: int
    overused: int
    euler: int


def _edge_keys(mesh: Mesh, edges: np.ndarray) -> np.ndarray:
    """Undirected edges as sortable byte keys of their two endpoints' float32 coordinates."""
    p = mesh.vertices[edges]  # (E, 2, 3)
    a, b = p[:, 0], p[:, 1]
    first = np.where(
        (a[:, 0] < b[:, 0])
        | (
            (a[:, 0] == b[:, 0])
            & ((a[:, 1] < b[:, 1]) | ((a[:, 1] == b[:, 1]) & (a[:, 2] <= b[:, 2])))
        ),
        0,
        1,
    )
    lo = np.where(first[:, None] == 0, a, b)
    hi = np.where(first[:, None] == 0, b, a)
    keys = np.ascontiguousarray(np.concatenate([lo, hi], 1)).view(np.dtype((np.void, 24))).ravel()
    return np.sort(keys)


def brick_seams(mesh: Mesh, z_bottom: float, z_top: float) -> Seams:
    """Open edges of one brick's mesh, sorted by plane, and its Euler characteristic (edges
    counted without sorting them, :func:`~scaffold.geometry.mesh.edge_uses`; only the few
    open edges get sorted keys)."""
    from scaffold.geometry.mesh import edge_uses

    return _seams(mesh, edge_uses(mesh), z_bottom, z_top)


def _seams(mesh: Mesh, uses, z_bottom: float, z_top: float) -> Seams:
    """:func:`brick_seams` from the mesh's :class:`~scaffold.geometry.mesh.EdgeUses`."""
    z = mesh.vertices[uses.open][:, :, 2]
    on_bottom = (z == np.float32(z_bottom)).all(1)
    on_top = (z == np.float32(z_top)).all(1)
    stray = int(np.count_nonzero(~(on_bottom | on_top)))
    return Seams(
        _edge_keys(mesh, uses.open[on_bottom]),
        _edge_keys(mesh, uses.open[on_top]),
        stray,
        uses.overused,
        uses.euler_number(len(mesh.faces)),
    )
