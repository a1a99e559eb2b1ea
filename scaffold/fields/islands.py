"""Loose solid pieces and closed pores of a solid function, found and removed on its
grid (6-connected labels: SciPy on the host, Warp union-find where the field lives).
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
        Solid function (modified in place unless ``keep``). An ndarray is labelled by SciPy; a
        Warp array where it is, by union-find (:mod:`kernels.components`; the same pieces as
        SciPy's on Warp's CPU and on CUDA, tested on an H100).
    grid : Grid
    keep : bool
        Only count them.
    """
    if not isinstance(field, np.ndarray):
        return _remove_islands_device(field, grid, keep)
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
