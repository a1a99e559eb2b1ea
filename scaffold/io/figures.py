"""PNG figures of an analysis (matplotlib, Agg backend), each written whole or not at all.

:func:`write_figures` writes, for the shown slice: ``segmentation.png`` (grey slice with the
bone outlined and tinted), ``thickness.png`` (local thickness of bone and pores, 3-D input only),
``quantized.png`` (the ``l``-level image), ``profiles.png`` (P_x and P_y with their fitted Bezier
segments, like Fig. 4 of Ahsan et al.) and ``porosity_map.png`` (when a map was made).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scaffold.io.files import atomic_write


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _extent(shape2d, vox_yx):
    ny, nx = shape2d
    hy, hx = vox_yx
    return (-0.5 * hx, (nx - 0.5) * hx, (ny - 0.5) * hy, -0.5 * hy)


def _save(fig, path: Path) -> Path:
    plt = _pyplot()
    try:
        with atomic_write(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=120, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def _segmentation(a, folder: Path) -> Path:
    plt = _pyplot()
    k, vox = a.slice_index, a.volume.voxel_size_mm
    grey = a.slice_grey.astype(np.float32)
    ext = _extent(grey.shape, vox[1:])
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    axes[0].imshow(grey, cmap="gray", extent=ext)
    axes[0].set_title(f"slice {k}: grey values")
    axes[1].imshow(grey, cmap="gray", extent=ext)
    tint = np.zeros((*grey.shape, 4), dtype=np.float32)
    tint[a.slice_mask] = (1.0, 0.2, 0.1, 0.45)
    axes[1].imshow(tint, extent=ext)
    if a.slice_mask.any() and not a.slice_mask.all():
        ys, xs = np.arange(grey.shape[0]) * vox[1], np.arange(grey.shape[1]) * vox[2]
        axes[1].contour(
            xs, ys, a.slice_mask.astype(float), levels=[0.5], colors="yellow", linewidths=0.6
        )
    seg = a.report["segmentation"]
    axes[1].set_title(
        f"bone (red): {seg['method']} threshold {seg['threshold']:.4g}, "
        f"BV/TV {a.report['bv_tv']:.3f}"
    )
    for ax in axes:
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
    return _save(fig, folder / "segmentation.png")


def _thickness(a, folder: Path) -> Path:
    plt = _pyplot()
    vox = a.volume.voxel_size_mm
    ext = _extent(a.slice_mask.shape, vox[1:])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, field, phase, name, key in (
        (axes[0], a.slice_thickness_mm, a.slice_mask, "bone: local thickness", "tb_th_mm"),
        (
            axes[1],
            a.slice_spacing_mm,
            ~a.slice_mask & a.slice_roi,
            "pores: local thickness",
            "tb_sp_mm",
        ),
    ):
        img = np.where(phase, field * 1000.0, np.nan)
        im = ax.imshow(img, cmap="viridis", extent=ext)
        fig.colorbar(im, ax=ax, label="diameter [um]", shrink=0.8)
        ax.set_title(f"{name} (mean {a.report[key] * 1000:.1f} um)")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
    return _save(fig, folder / "thickness.png")


def _quantized(a, folder: Path) -> Path:
    plt = _pyplot()
    levels = a.report["profiles"]["quantize_levels"]
    ext = _extent(a.quantized.shape, a.volume.voxel_size_mm[1:])
    fig, ax = plt.subplots(figsize=(6, 5))
    im = ax.imshow(
        a.quantized, cmap=plt.get_cmap("viridis", levels), vmin=-0.5, vmax=levels - 0.5, extent=ext
    )
    fig.colorbar(im, ax=ax, ticks=range(levels), label="level", shrink=0.8)
    ax.set_title(f"slice {a.slice_index} quantised to l = {levels} levels")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    return _save(fig, folder / "quantized.png")


def _profiles(a, folder: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, axis in zip(axes, ("x", "y"), strict=True):
        profile, fit = a.profiles[axis]
        ax.plot(np.arange(profile.size), profile, ".", color="0.4", ms=3, label="mean profile")
        colours = plt.get_cmap("tab10")
        for n, seg in enumerate(fit.segments):
            t = np.linspace(seg.start, seg.stop, max(8, 4 * (seg.stop - seg.start)))
            ax.plot(t, seg.evaluate(t), "-", color=colours(n % 10), lw=1.6)
            ax.axvline(seg.start, color="0.85", lw=0.6, zorder=0)
        ax.set_xlabel(f"{axis} [pixels]")
        ax.set_ylabel(f"mean quantised value P_{axis}")
        ax.set_title(
            f"P_{axis}: {len(fit.segments)} Bezier segments (s = {fit.initial_points}, "
            f"E_thr = {fit.mse_threshold:g})"
        )
    axes[0].legend(loc="best", fontsize=8)
    return _save(fig, folder / "profiles.png")


def _porosity(a, folder: Path) -> Path:
    plt = _pyplot()
    k = a.slice_index
    maps = [(a.porosity_map, "3-D window")]
    if a.porosity_slices is not None and not a.volume.is_2d:
        maps.append((a.porosity_slices, "in-plane window"))
    fig, axes = plt.subplots(1, len(maps), figsize=(5.5 * len(maps), 5), squeeze=False)
    for ax, (pm, name) in zip(axes[0], maps, strict=True):
        # a map kept every s-th voxel: its sample nearest the shown slice
        stride = pm.voxel_size_mm[0] / a.volume.voxel_size_mm[0]
        row = min(pm.porosity.shape[0] - 1, int(round(k / stride)))
        ext = _extent(pm.porosity.shape[1:], pm.voxel_size_mm[1:])
        im = ax.imshow(pm.porosity[row], cmap="magma", vmin=0, vmax=1, extent=ext)
        fig.colorbar(im, ax=ax, label="porosity (void fraction)", shrink=0.8)
        win = " x ".join(f"{w:.3g}" for w in pm.window_mm if w > 0)
        ax.set_title(f"slice {k}, {name} {win} mm")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
    return _save(fig, folder / "porosity_map.png")


def write_figures(analysis, folder) -> list[Path]:
    """Write the PNGs of ``analysis`` (a :class:`scaffold.imaging.analysis.Analysis`) into
    ``folder`` (created if missing, its parent must exist); returns the files written."""
    folder = Path(folder)
    if not folder.parent.resolve().is_dir():
        raise ValueError(f"cannot write figures to {folder}: {folder.parent} does not exist")
    folder.mkdir(exist_ok=True)
    out = [
        _segmentation(analysis, folder),
        _quantized(analysis, folder),
        _profiles(analysis, folder),
    ]
    if analysis.slice_thickness_mm is not None:
        out.append(_thickness(analysis, folder))
    if analysis.porosity_map is not None:
        out.append(_porosity(analysis, folder))
    return out
