"""Toolpath files: G-code, the hierarchical JSON toolpath, and preview figures.

Every file is written whole or not at all (:func:`scaffold.io.files.atomic_write`). The JSON
toolpath is layers -> paths -> points, each path with its valve state (``open`` for a deposition,
``closed`` for the travel to the next one), plus each layer's outline and the design's target
porosity per region (what ``scaffold verify --plan`` checks against)::

    {"format": "warp-scaffold toolpath", "version": 1, "units": {...},
     "diameter_mm": D, "layer_height_mm": h, "theta_deg": theta,
     "layers": [{"index", "z_mm", "walk_deg", "offsets_mm", "spacings_mm",
                 "outline": [{"exterior": [[x, y], ...], "holes": [...]}],
                 "paths": [{"valve": "open", "points": [[x, y, z], ...],
                            "spacing_mm": [...]}, {"valve": "closed", ...}, ...]}],
     "regions": [{"layers": [0, 1], "bounds": [...], "target_porosity": p}, ...]}
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from scaffold.io.files import atomic_write, write_json
from scaffold.printer.toolpath import Toolpath, outline_to_rings

FORMAT = "warp-scaffold toolpath"
FORMAT_VERSION = 1


def toolpath_document(toolpath: Toolpath, *, meta: dict | None = None) -> dict:
    """The JSON-ready hierarchical toolpath (see the module docstring)."""
    layers = []
    rounded: dict[float, float] = {}  # round(s, 5) of each spacing (a few values per layer)
    for layer in toolpath.layers:
        z = layer.z_mm
        # every path's points of the layer rounded and listed at once (the same values as
        # path by path: the rounding is elementwise), then cut into the paths
        counts = [len(path.points) for path in layer.paths]
        if layer.paths:
            xy = np.concatenate([path.points for path in layer.paths])
            rows = np.column_stack([xy, np.full(len(xy), z)]).round(4).tolist()
        cuts = np.concatenate([[0], np.cumsum(counts, dtype=np.intp)]).tolist()
        paths = []
        prev = None
        for j, path in enumerate(layer.paths):
            if prev is not None:
                paths.append(
                    {"valve": "closed", "points": [[*prev, z], [*path.points[0].tolist(), z]]}
                )
            spacing = []
            for s in path.spacing_mm.tolist():
                if not math.isfinite(s):
                    spacing.append(None)
                    continue
                r = rounded.get(s) if s > 0 else None  # (-0.0 and 0.0 share a key)
                if r is None:
                    r = round(s, 5)
                    if s > 0:
                        rounded[s] = r
                spacing.append(r)
            paths.append(
                {"valve": "open", "points": rows[cuts[j] : cuts[j + 1]], "spacing_mm": spacing}
            )
            prev = path.points[-1].tolist()
        layers.append(
            {
                "index": layer.index,
                "z_mm": layer.z_mm,
                "walk_deg": layer.walk_deg,
                "offsets_mm": np.round(layer.offsets_mm, 6).tolist(),
                "spacings_mm": np.round(layer.spacings_mm, 6).tolist(),
                "outline": outline_to_rings(layer.outline),
                "paths": paths,
            }
        )
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "units": {"length": "mm", "angle": "deg"},
        "diameter_mm": toolpath.diameter_mm,
        "layer_height_mm": toolpath.layer_height_mm,
        "theta_deg": toolpath.theta_deg,
        "meta": meta or {},
        "layers": layers,
        "regions": list(toolpath.regions),
    }


def write_toolpath_json(path: str | os.PathLike, toolpath: Toolpath, *, meta=None) -> Path:
    """Write the hierarchical JSON toolpath atomically."""
    return write_json(path, toolpath_document(toolpath, meta=meta))


def read_toolpath_json(path: str | os.PathLike) -> dict:
    """Read a JSON toolpath written by :func:`write_toolpath_json` (``ValueError`` if not one)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"toolpath file {p} does not exist")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p} is not a JSON toolpath: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{p} is not a {FORMAT!r} JSON file (written by scaffold toolpath)")
    for key in ("diameter_mm", "theta_deg", "layers"):
        if key not in doc:
            raise ValueError(f"JSON toolpath {p} lacks {key!r}")
    return doc


def write_gcode(path: str | os.PathLike, text: str) -> Path:
    """Write G-code text atomically."""
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return Path(path)


def _save(fig, path: Path) -> None:
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=120)


def write_previews(
    folder: str | os.PathLike,
    toolpath: Toolpath,
    *,
    design_map=None,
    image_map=None,
    extent=None,
    comparison: dict | None = None,
) -> list[Path]:
    """PNG previews: each layer's paths coloured by strand spacing; porosity maps side by side.

    Parameters
    ----------
    folder : path-like
        Existing folder.
    toolpath : Toolpath
    design_map, image_map : (ny, nx) float, optional
        Porosity of the design (eq. 4) and of the image, NaN outside (the paper's Fig. 9).
    extent : (4,) float [mm], optional
        ``(xmin, xmax, ymin, ymax)`` of the maps.
    comparison : dict of str -> (ny, nx) float, optional
        Other designs' porosity maps, titled by their keys (e.g. ``'paper (31.2 %)'``), drawn
        beside the image and, with their region-by-region error, in ``designs_compared.png``.

    Returns
    -------
    list of Path
        The files written (``layer_000.png``, ..., ``porosity_maps.png``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    out_dir = Path(folder)
    if not out_dir.is_dir():
        raise ValueError(f"preview folder {out_dir} does not exist")
    written = []
    spc = [s for layer in toolpath.layers for s in layer.spacings_mm]
    # colour range: 2nd-98th percentile, so a few very wide spacings do not flatten the rest
    lo, hi = (float(v) for v in np.percentile(spc, [2, 98])) if spc else (0.0, 1.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5 * lo, hi + 0.5 * hi
    norm = matplotlib.colors.Normalize(vmin=lo, vmax=hi)
    for layer in toolpath.layers:
        fig, ax = plt.subplots(figsize=(6, 6))
        for poly in getattr(layer.outline, "geoms", [layer.outline]):
            for ring in (poly.exterior, *poly.interiors):
                xy = np.asarray(ring.coords)
                ax.plot(xy[:, 0], xy[:, 1], color="0.3", lw=0.8)
        segs, vals, links = [], [], []
        for path in layer.paths:
            pts = path.points
            for k in range(len(pts) - 1):
                if math.isfinite(path.spacing_mm[k]):
                    segs.append(pts[k : k + 2])
                    vals.append(path.spacing_mm[k])
                else:
                    links.append(pts[k : k + 2])
        if segs:
            lc = LineCollection(segs, array=np.asarray(vals), cmap="viridis", norm=norm, lw=1.0)
            ax.add_collection(lc)
            fig.colorbar(
                lc, ax=ax, shrink=0.8, extend="both", label="strand spacing [mm] (links red)"
            )
        if links:
            ax.add_collection(LineCollection(links, colors="tab:red", lw=0.8))
        ax.set_aspect("equal")
        ax.autoscale()
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_title(
            f"layer {layer.index}  z {layer.z_mm:.3f} mm  walk {layer.walk_deg:g} deg  "
            f"{len(layer.paths)} paths"
        )
        p = out_dir / f"layer_{layer.index:03d}.png"
        fig.tight_layout()
        _save(fig, p)
        plt.close(fig)
        written.append(p)
    if design_map is not None and image_map is not None:
        fig, axes = plt.subplots(1, 2, figsize=(11, 5))
        for ax, data, title in (
            (axes[0], design_map, "design (eq. 4)"),
            (axes[1], image_map, "image"),
        ):
            im = ax.imshow(data, origin="lower", extent=extent, cmap="magma", vmin=0.0, vmax=1.0)
            ax.set_title(f"porosity: {title}")
            ax.set_xlabel("x [mm]")
            ax.set_ylabel("y [mm]")
        fig.colorbar(im, ax=axes, shrink=0.8, label="porosity (void fraction)")
        p = out_dir / "porosity_maps.png"
        _save(fig, p)
        plt.close(fig)
        written.append(p)
    if comparison and image_map is not None:
        written.append(_agreement_figure(out_dir, plt, comparison, image_map, extent))
    return written


def _agreement_figure(out_dir: Path, plt, comparison: dict, image_map, extent) -> Path:
    """Each design's porosity map over its relative error map against the image."""
    img = np.asarray(image_map, dtype=np.float64)
    n = len(comparison)
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 7.5), squeeze=False)
    for j, (title, design) in enumerate(comparison.items()):
        dm = np.asarray(design, dtype=np.float64)
        ok = np.isfinite(dm) & np.isfinite(img) & (img > 0)
        err = np.full(img.shape, np.nan)
        err[ok] = np.abs(dm[ok] - img[ok]) / img[ok] * 100.0
        top = axes[0, j].imshow(dm, origin="lower", extent=extent, cmap="magma", vmin=0.0, vmax=1.0)
        axes[0, j].set_title(f"design: {title}")
        bottom = axes[1, j].imshow(
            err, origin="lower", extent=extent, cmap="viridis", vmin=0.0, vmax=100.0
        )
        axes[1, j].set_title("|design - image| / image [%]")
        for ax in axes[:, j]:
            ax.set_xlabel("x [mm]")
            ax.set_ylabel("y [mm]")
    fig.colorbar(top, ax=axes[0].tolist(), shrink=0.8, label="porosity")
    fig.colorbar(bottom, ax=axes[1].tolist(), shrink=0.8, label="relative error [%]")
    p = out_dir / "designs_compared.png"
    _save(fig, p)
    plt.close(fig)
    return p
