"""Loose solid pieces and closed pores of a solid function, found and removed on its
grid (6-connected pieces: runs along x joined by union-find on the host's CPU cores, Warp
union-find over the nodes where the field lives on a GPU).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scaffold.design.specs import Grid


@dataclass(frozen=True)
class Islands:
    """Solid pieces not connected to the main body, and pores closed off from the outside.

    Attributes
    ----------
    count : int
        Loose solid pieces found (and removed unless kept).
    volume_mm3 : float
        Their volume, counted as nodes x voxel^3.
    removed : bool
    cavities : int
        Enclosed pores (void not connected to the outside) found and filled with solid
        (unless kept): a closed pore can be neither seeded nor perfused, and traps powder.
    cavity_volume_mm3 : float
    """

    count: int
    volume_mm3: float
    removed: bool
    cavities: int = 0
    cavity_volume_mm3: float = 0.0


def border_labels(labels: np.ndarray) -> np.ndarray:
    """Distinct labels (0 included) on the six faces of a labelled volume."""
    faces = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
    return np.unique(np.concatenate([f.ravel() for f in faces]))


def remove_islands(field, grid: Grid, *, keep: bool = False) -> Islands:
    """Make loose solid pieces void and enclosed pores solid, in place.

    Pieces are face-connected (6-connectivity) components: solid not connected to the largest
    solid component, and void not connected to the grid's border (the outside).

    Parameters
    ----------
    field : (nz, ny, nx) float32 ndarray, or wp.array3d
        Solid function (modified in place unless ``keep``). An ndarray is labelled as runs
        along x joined by union-find, z slabs in parallel on the CPU (:func:`phase_pieces`);
        a Warp array where it is, by union-find over the nodes (:mod:`kernels.components`).
        Both give the same pieces as SciPy's labels (tested; on CUDA on an H100).
    grid : Grid
    keep : bool
        Only count them.
    """
    if not isinstance(field, np.ndarray):
        return _remove_islands_device(field, grid, keep)
    return _remove_islands_runs(field, grid, keep)


def _remove_islands_scipy(field: np.ndarray, grid: Grid, keep: bool) -> Islands:
    """:func:`remove_islands` by SciPy's labels of the nodes (the reference of the tests)."""
    from scipy import ndimage

    cell = grid.voxel**3
    labels, n = ndimage.label(field <= 0)
    loose, count = 0, 0
    if n > 1:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        main = int(np.argmax(sizes))
        loose, count = int(sizes.sum() - sizes[main]), n - 1
        if not keep:
            mask = (labels != main) & (labels != 0)
            field[mask] = np.maximum(np.abs(field[mask]), 1e-6)
    labels, n = ndimage.label(field > 0)
    cavities, cavity_nodes = 0, 0
    if n > 1:
        border = border_labels(labels)
        enclosed = np.ones(n + 1, bool)
        enclosed[0] = False
        enclosed[border] = False
        mask = enclosed[labels]
        cavities, cavity_nodes = int(enclosed.sum()), int(mask.sum())
        if cavities and not keep:
            field[mask] = -np.maximum(np.abs(field[mask]), 1e-6)
    return Islands(
        count=count,
        volume_mm3=loose * cell,
        removed=not keep,
        cavities=cavities,
        cavity_volume_mm3=cavity_nodes * cell,
    )


@dataclass(frozen=True)
class PhasePieces:
    """The 6-connected pieces of one phase of a field, as runs along x.

    Attributes
    ----------
    first, counts : (nz, ny) int32
        Each row's first run and its number of runs (runs in raster order).
    starts, ends : (R,) int32
        Each run's first x and one past its last.
    root : (R,) int32
        Each run's piece, named by its first run in raster order.
    """

    first: np.ndarray
    counts: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    root: np.ndarray

    @property
    def lengths(self) -> np.ndarray:
        return self.ends - self.starts

    def sizes(self) -> np.ndarray:
        """(R,) nodes of the piece each run names (0 for runs that are not roots)."""
        return np.bincount(self.root, weights=self.lengths, minlength=len(self.root)).astype(
            np.int64
        )

    def labels(self) -> np.ndarray:
        """(R,) int32: each run's piece, numbered from 1 in raster order (the label SciPy's
        ``ndimage.label`` gives its nodes)."""
        number = np.cumsum(self.root == np.arange(len(self.root)), dtype=np.int32)
        return number[self.root]

    def on_border(self, nx: int, *, front: bool = True, back: bool = True) -> np.ndarray:
        """(R,) bool: runs with a node on the grid's x or y faces, or in its first (``front``)
        or last (``back``) z plane; ``nx`` nodes a row."""
        nz, ny = self.counts.shape
        rows = np.repeat(np.arange(nz * ny), self.counts.ravel())
        i, j = rows // ny, rows % ny
        edge = (j == 0) | (j == ny - 1) | (self.starts == 0) | (self.ends == nx)
        if front:
            edge |= i == 0
        if back:
            edge |= i == nz - 1
        return edge

    def label_rows(self, labels: np.ndarray, i0: int, i1: int, nx: int) -> np.ndarray:
        """``(i1 - i0, ny, nx)`` int32: the z planes ``i0 .. i1 - 1`` with each run's nodes set
        to its entry of ``labels`` (R,) int32, the other phase's nodes 0."""
        from kernels import fields as kf
        from scaffold.runtime.device import warp

        wp = warp()
        ny = self.counts.shape[1]
        out = wp.zeros((i1 - i0, ny, nx), dtype=int, device="cpu")
        if i1 > i0:
            wp.launch(
                kf.label_runs_kernel, dim=(i1 - i0, ny),
                inputs=[self.runs(), 0, i0, _int_array(labels), i0], outputs=[out], device="cpu",
            )  # fmt: skip
        return out.numpy()

    def runs(self):
        """:class:`kernels.fields.PhaseRuns` of these runs (Warp CPU views, not copies)."""
        return _phase_runs(*(_int_array(a) for a in (self.first, self.counts, self.starts,
                                                       self.ends)))  # fmt: skip


def phase_pieces(field: np.ndarray, phase: int, *, threads: int | None = None) -> PhasePieces:
    """Pieces of ``phase`` (1 solid ``f <= 0``, 0 void) of a field on the host, 6-connected.

    Runs along x are found per row and joined by union-find to the runs of the rows below and
    behind that share a column (:mod:`kernels.fields`), z slabs in parallel threads, then the
    slabs' first planes to the slab before. Each piece is named by its first run in raster
    order, so pieces come in the order SciPy's ``ndimage.label`` numbers them.
    """
    from kernels import fields as kf

    runs = _find_runs(kf.phase_runs_kernel, [_field_view(field), phase], field.shape, threads)
    return _join_runs(*runs, threads)


def solid_and_void_pieces(
    field: np.ndarray, *, threads: int | None = None
) -> tuple[PhasePieces, PhasePieces]:
    """:func:`phase_pieces` of both phases of a field: the void's runs are the gaps between
    the solid's (the field is read once, not twice)."""
    from kernels import fields as kf

    solid = _find_runs(kf.phase_runs_kernel, [_field_view(field), 1], field.shape, threads)
    gaps = [_phase_runs(*solid[:2], *solid[3:5]), int(field.shape[2])]
    void = _find_runs(kf.gap_runs_kernel, gaps, field.shape, threads)
    return _join_runs(*solid, threads), _join_runs(*void, threads)


def _field_view(field: np.ndarray):
    from scaffold.runtime.device import warp

    data = np.ascontiguousarray(field, dtype=np.float32)
    return warp().array(data, dtype=float, device="cpu", copy=False)


def _find_runs(kernel, head: list, shape, threads):
    """One phase's runs from ``kernel(*head, z0, zw, first, emit, counts, starts, ends)``
    (:func:`kernels.fields.phase_runs_kernel` or :func:`~kernels.fields.gap_runs_kernel`):
    their number per row, then (from the rows' prefix sums) the runs; as (first, counts Warp
    arrays, counts ndarray, starts, ends Warp arrays, number of runs)."""
    from scaffold.fields.solid import launch_z
    from scaffold.runtime.device import warp

    wp = warp()
    nz, ny, _ = shape
    counts = wp.zeros((nz, ny), dtype=int, device="cpu")
    none = wp.empty(0, dtype=int, device="cpu")
    launch_z(kernel, (nz, ny), head, [counts, 0], [counts, none, none], "cpu", threads=threads)
    c = counts.numpy()
    first = np.zeros(nz * ny, np.int64)
    np.cumsum(c.ravel()[:-1], out=first[1:])
    runs = int(first[-1] + c.ravel()[-1]) if len(first) else 0
    if runs >= 2**31:
        raise ValueError(f"{runs:,} runs of one phase are over int32 indices: use --max-memory")
    first = wp.array(first.astype(np.int32).reshape(nz, ny), dtype=int, device="cpu")
    starts = wp.empty(max(runs, 1), dtype=int, device="cpu")
    ends = wp.empty(max(runs, 1), dtype=int, device="cpu")
    launch_z(kernel, (nz, ny), head, [first, 1], [counts, starts, ends], "cpu", threads=threads)
    return first, counts, c, starts, ends, runs


def _join_runs(first, counts, c, starts, ends, runs: int, threads) -> PhasePieces:
    """:class:`PhasePieces` of :func:`_find_runs`' runs, joined by union-find."""
    from kernels import fields as kf
    from scaffold.fields.solid import launch_z, z_slabs
    from scaffold.runtime.device import warp

    wp = warp()
    nz = c.shape[0]
    parent = wp.array(np.arange(max(runs, 1), dtype=np.int32), dtype=int, device="cpu")
    head = [_phase_runs(first, counts, starts, ends)]
    launch_z(kf.unite_runs_kernel, (nz,), head, [], [parent], "cpu", threads=threads)
    seams = [a for a, _ in z_slabs(nz, "cpu", threads=threads)[1:]]
    if seams:
        planes = wp.array(seams, dtype=int, device="cpu")
        wp.launch(
            kf.unite_planes_kernel, dim=len(seams), inputs=[*head, planes], outputs=[parent],
            device="cpu",
        )  # fmt: skip
    root = parent.numpy()[:runs]
    while True:  # pointer jumping to the roots (parents never point past their run)
        up = root[root]
        if np.array_equal(up, root):
            break
        root = up
    return PhasePieces(
        first=first.numpy(), counts=c, starts=starts.numpy()[:runs], ends=ends.numpy()[:runs],
        root=root,
    )  # fmt: skip


def _phase_runs(first, counts, starts, ends):
    """:class:`kernels.fields.PhaseRuns` of four Warp arrays, for the runs' kernels."""
    from kernels.fields import PhaseRuns

    runs = PhaseRuns()
    runs.first, runs.counts, runs.starts, runs.ends = first, counts, starts, ends
    return runs


def _int_array(a: np.ndarray):
    """A Warp CPU int32 view of ``a`` (a copy only where it is not C-contiguous int32)."""
    from scaffold.runtime.device import warp

    wp = warp()
    a = np.ascontiguousarray(a, dtype=np.int32)
    return wp.array(a if a.size else np.zeros(1, np.int32), dtype=int, device="cpu", copy=False)


def _uint8_array(mask: np.ndarray):
    """A Warp CPU uint8 view of a bool mask."""
    from scaffold.runtime.device import warp

    wp = warp()
    flags = np.ascontiguousarray(mask, dtype=bool).view(np.uint8)
    return wp.array(flags if flags.size else np.zeros(1, np.uint8), dtype=wp.uint8, device="cpu",
                    copy=False)  # fmt: skip


def set_runs(field: np.ndarray, pieces: PhasePieces, flagged: np.ndarray, sign: float, *,
             threads=None):  # fmt: skip
    """Nodes of the runs ``flagged`` (R,) bool set to ``sign * max(|f|, 1e-6)``, in place
    (``sign`` 1 makes them void, -1 solid)."""
    from kernels import fields as kf
    from scaffold.fields.solid import launch_z
    from scaffold.runtime.device import warp

    wp = warp()
    nz, ny, _ = field.shape
    f = wp.array(field, dtype=float, device="cpu", copy=False)
    launch_z(
        kf.set_runs_kernel, (nz, ny), [pieces.runs()], [_uint8_array(flagged), float(sign)], [f],
        "cpu", threads=threads,
    )  # fmt: skip


def piece_contacts(
    solid: PhasePieces,
    void: PhasePieces,
    flagged: np.ndarray,
    *,
    threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Which solid pieces touch which void pieces (6-connected) of one field.

    Parameters
    ----------
    solid, void : PhasePieces
        The field's solid and void pieces (:func:`phase_pieces` with 1 and 0).
    flagged : (Rv,) bool
        Void runs whose contacts are only marked, not listed (e.g. the outside's).

    Returns
    -------
    near : (Rs,) bool
        Solid runs face-adjacent to a ``flagged`` void run.
    pairs : (K, 2) int64
        The distinct (solid label, void label) pairs (labels of :meth:`PhasePieces.labels`)
        of face-adjacent nodes whose void run is not ``flagged``, sorted by solid label, then
        void label.
    """
    from kernels import fields as kf
    from scaffold.fields.solid import launch_z
    from scaffold.runtime.device import warp

    wp = warp()
    nz, ny = solid.counts.shape
    s_labels, v_labels = solid.labels(), void.labels()
    runs = [solid.runs(), void.runs()]
    labels = [_int_array(s_labels), _int_array(v_labels)]
    flags = _uint8_array(flagged)
    counts = wp.zeros((nz, ny), dtype=int, device="cpu")
    near = wp.zeros(max(1, len(s_labels)), dtype=wp.uint8, device="cpu")
    none = wp.empty(0, dtype=int, device="cpu")
    launch_z(
        kf.piece_contacts_kernel, (nz, ny), runs, [*labels, flags, counts, 0],
        [counts, near, none, none], "cpu", threads=threads,
    )  # fmt: skip
    c = counts.numpy().ravel()
    first = np.zeros(len(c), np.int64)
    np.cumsum(c[:-1], out=first[1:])
    total = int(first[-1] + c[-1]) if len(c) else 0
    pairs = np.zeros((0, 2), np.int64)
    if total:
        if total >= 2**31:
            raise ValueError(f"{total:,} contacts are over int32 indices: use --max-memory")
        first = wp.array(first.astype(np.int32).reshape(nz, ny), dtype=int, device="cpu")
        out = [wp.empty(total, dtype=int, device="cpu") for _ in range(2)]
        launch_z(
            kf.piece_contacts_kernel, (nz, ny), runs, [*labels, flags, first, 1],
            [counts, near, *out], "cpu", threads=threads,
        )  # fmt: skip
        pairs = unique_pairs(out[0].numpy(), out[1].numpy(), int(v_labels.max(initial=0)))
    return near.numpy()[: len(s_labels)].astype(bool), pairs


def unique_pairs(a: np.ndarray, b: np.ndarray, b_max: int) -> np.ndarray:
    """(K, 2) int64: the distinct pairs ``(a[n], b[n])`` of non-negative integers (``b`` at
    most ``b_max``), sorted by ``a``, then ``b`` (``np.unique`` of the rows, by one 1-D
    ``np.unique`` of int64 keys after dropping repeats of the previous pair)."""
    keys = np.asarray(a, np.int64) * (b_max + 1)
    keys += b
    if len(keys) > 1:
        keys = keys[np.concatenate([[True], keys[1:] != keys[:-1]])]
    keys = np.unique(keys)
    return np.stack([keys // (b_max + 1), keys % (b_max + 1)], 1)


def _remove_islands_runs(field: np.ndarray, grid: Grid, keep: bool, threads=None) -> Islands:
    """:func:`remove_islands` on the host, by runs (:func:`phase_pieces`): the same pieces and
    the same changed values as :func:`_remove_islands_scipy`, in the same order (loose solid
    first, then the void, loose pieces included, is labelled)."""
    if field.dtype != np.float32 or not field.flags.c_contiguous:
        raise TypeError(f"remove_islands takes a C-contiguous float32 field, got {field.dtype}")
    cell = grid.voxel**3
    nx = field.shape[2]
    solid = phase_pieces(field, 1, threads=threads)
    roots = solid.root == np.arange(len(solid.root))
    loose, count = 0, 0
    if roots.sum() > 1:
        sizes = solid.sizes()
        main = int(np.argmax(sizes))  # ties: the first in raster order, as SciPy's labels
        loose, count = int(sizes.sum() - sizes[main]), int(roots.sum()) - 1
        if not keep:
            set_runs(field, solid, solid.root != main, 1.0, threads=threads)
    del solid
    void = phase_pieces(field, 0, threads=threads)
    roots = void.root == np.arange(len(void.root))
    cavities, cavity_nodes = 0, 0
    if roots.sum() > 1:
        outside = np.zeros(len(void.root), bool)
        outside[void.root[void.on_border(nx)]] = True
        enclosed = roots & ~outside
        cavities = int(enclosed.sum())
        if cavities:
            cavity_nodes = int(void.sizes()[enclosed].sum())
            if not keep:
                set_runs(field, void, enclosed[void.root], -1.0, threads=threads)
    return Islands(
        count=count,
        volume_mm3=loose * cell,
        removed=not keep,
        cavities=cavities,
        cavity_volume_mm3=cavity_nodes * cell,
    )


def _label_phase(wp, cc, field, solid: int):
    """Union-find labels of one phase of ``field`` (every node's root), on its device."""
    dev = field.device
    parent = wp.empty(field.size, dtype=int, device=dev)
    wp.launch(cc.iota_kernel, dim=field.size, outputs=[parent], device=dev)
    wp.launch(cc.unite_grid_kernel, dim=field.shape, inputs=[field, solid, parent], device=dev)
    wp.launch(cc.flatten_kernel, dim=field.size, outputs=[parent], device=dev)
    return parent


def _remove_islands_device(field, grid: Grid, keep: bool) -> Islands:
    """:func:`remove_islands` on the field's device: the same pieces as SciPy's labels."""
    from kernels import components as cc
    from scaffold.runtime.device import warp

    wp = warp()
    dev = field.device
    flag = int(keep)
    parent = _label_phase(wp, cc, field, 1)
    size = wp.zeros(field.size, dtype=int, device=dev)
    totals = wp.zeros(2, dtype=int, device=dev)
    wp.launch(
        cc.component_sizes_kernel, dim=field.shape, inputs=[field, 1, parent],
        outputs=[size, totals], device=dev,
    )  # fmt: skip
    solid_nodes, pieces = (int(v) for v in totals.numpy())
    loose, count = 0, 0
    if pieces > 1:
        best = wp.array([0, field.size], dtype=int, device=dev)
        wp.launch(cc.max_size_kernel, dim=field.size, inputs=[size], outputs=[best], device=dev)
        wp.launch(cc.largest_root_kernel, dim=field.size, inputs=[size], outputs=[best], device=dev)
        largest, main = (int(v) for v in best.numpy())
        loose, count = solid_nodes - largest, pieces - 1
        wp.launch(
            cc.clear_loose_kernel, dim=field.shape, inputs=[field, parent, main, flag], device=dev
        )
    del size
    parent = _label_phase(wp, cc, field, 0)
    cavities, cavity_nodes = 0, 0
    roots = wp.zeros(1, dtype=int, device=dev)
    wp.launch(
        cc.count_roots_grid_kernel, dim=field.shape, inputs=[field, 0, parent], outputs=[roots],
        device=dev,
    )  # fmt: skip
    if int(roots.numpy()[0]) > 1:  # as on the host: the only void piece is never filled
        totals.zero_()
        outside = wp.zeros(field.size, dtype=wp.uint8, device=dev)
        wp.launch(
            cc.mark_border_kernel, dim=field.shape, inputs=[field, parent], outputs=[outside],
            device=dev,
        )  # fmt: skip
        wp.launch(
            cc.fill_cavities_kernel, dim=field.shape, inputs=[field, parent, outside, 1],
            outputs=[totals], device=dev,
        )  # fmt: skip
        cavity_nodes, cavities = (int(v) for v in totals.numpy())
    if cavities and not keep:
        wp.launch(
            cc.fill_cavities_kernel, dim=field.shape, inputs=[field, parent, outside, 0],
            outputs=[totals], device=dev,
        )  # fmt: skip
    cell = grid.voxel**3
    return Islands(
        count=count,
        volume_mm3=loose * cell,
        removed=not keep,
        cavities=cavities,
        cavity_volume_mm3=cavity_nodes * cell,
    )
