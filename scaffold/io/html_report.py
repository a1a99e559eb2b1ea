"""A one-page HTML report of a run: no server, no external files, images embedded as base64 PNG,
interactive 3-D views drawn by an inlined WebGL script (:mod:`scaffold.io.viewer3d`).

:func:`render_html` lays out a title, a row of key numbers, tables (achieved vs target, the
scan's measures, the resolved recipe) and figures; :func:`write_html` writes it whole or not at
all. The two figures only a run has (the others come from :mod:`scaffold.io.figures` and
:mod:`scaffold.io.toolpath`) are drawn here: :func:`write_sections_figure` (cross-sections of the
scaffold mesh) and :func:`write_agreement_figure` (achieved vs target porosity per region).
"""

from __future__ import annotations

import base64
import html
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scaffold.io.files import atomic_write


@dataclass(frozen=True, kw_only=True)
class Figure:
    """A PNG shown in the report.

    Attributes
    ----------
    title : str
    png : bytes or path-like
        The PNG's bytes, or a file to read them from.
    caption : str
    """

    title: str
    png: object
    caption: str = ""


@dataclass(frozen=True, kw_only=True)
class Table:
    """A table shown in the report (cells are formatted by :func:`format_cell`).

    Attributes
    ----------
    title : str
    headers : list of str
    rows : list of list
    note : str
    """

    title: str
    headers: list
    rows: list = field(default_factory=list)
    note: str = ""


def format_cell(value) -> str:
    """A table cell as text: floats to 4 significant digits, None as an en dash."""
    if value is None:
        return "\u2013"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if v != v:
            return "\u2013"
        return f"{v:.4g}"
    return str(value)


def png_data_uri(png) -> str:
    """``data:image/png;base64,...`` of PNG bytes or a PNG file."""
    data = png if isinstance(png, (bytes, bytearray)) else Path(os.fspath(png)).read_bytes()
    if not bytes(data[:8]) == b"\x89PNG\r\n\x1a\n":
        raise ValueError("an embedded figure must be a PNG")
    return "data:image/png;base64," + base64.b64encode(bytes(data)).decode("ascii")


_STYLE = """
body { font-family: system-ui, -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif;
       margin: 24px auto; max-width: 1150px; color: #1d2330; background: #fff; }
h1 { font-size: 26px; margin: 0 0 4px 0; }
h2 { font-size: 19px; margin: 28px 0 8px 0; border-bottom: 2px solid #d9dee8; padding-bottom: 3px; }
.sub { color: #5a6478; margin: 0 0 16px 0; }
.keys { display: flex; flex-wrap: wrap; gap: 10px; }
.key { background: #eef3fb; border-radius: 8px; padding: 8px 14px; min-width: 130px; }
.key b { display: block; font-size: 20px; color: #0b3d91; }
.key span { font-size: 12px; color: #4a5468; }
table { border-collapse: collapse; margin: 6px 0 4px 0; font-size: 13px; }
th, td { border: 1px solid #cfd6e3; padding: 3px 8px; text-align: right; }
th { background: #f1f4f9; }
td:first-child, th:first-child { text-align: left; }
.note { font-size: 12px; color: #5a6478; margin: 2px 0 10px 0; }
figure { margin: 10px 0 18px 0; }
figure img { max-width: 100%; border: 1px solid #e1e5ee; }
figcaption { font-size: 13px; color: #3c4558; }
pre { background: #f6f8fb; padding: 10px; font-size: 12px; overflow-x: auto; }
.files td { text-align: left; font-family: ui-monospace, monospace; }
"""


def render_html(
    *,
    title: str,
    subtitle: str = "",
    key_numbers: list[tuple[str, str]] = (),
    tables: list[Table] = (),
    figures: list[Figure] = (),
    files: list[tuple[str, str]] = (),
    recipe: str | None = None,
    views: list = (),
) -> str:
    """The report as one self-contained HTML page.

    Parameters
    ----------
    title, subtitle : str
    key_numbers : list of (label, value text)
        Shown as tiles at the top.
    tables : list of Table
    figures : list of Figure
        Embedded as base64 PNG, in order.
    files : list of (what, path)
        The run's output files, listed.
    recipe : str, optional
        The resolved recipe (TOML), shown verbatim.
    views : list of View3D
        Interactive 3-D views (:mod:`scaffold.io.viewer3d`: the mesh, the toolpath layers),
        drawn by a small WebGL script inlined in the page.

    Returns
    -------
    str
    """
    e = html.escape
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{e(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{e(title)}</h1>",
    ]
    if subtitle:
        out.append(f'<p class="sub">{e(subtitle)}</p>')
    if key_numbers:
        out.append('<div class="keys">')
        for label, value in key_numbers:
            out.append(f'<div class="key"><b>{e(str(value))}</b><span>{e(label)}</span></div>')
        out.append("</div>")
    for table in tables:
        out.append(f"<h2>{e(table.title)}</h2><table><tr>")
        out.extend(f"<th>{e(str(h))}</th>" for h in table.headers)
        out.append("</tr>")
        for row in table.rows:
            out.append("<tr>" + "".join(f"<td>{e(format_cell(c))}</td>" for c in row) + "</tr>")
        out.append("</table>")
        if table.note:
            out.append(f'<p class="note">{e(table.note)}</p>')
    if views:
        out.append('<p class="note"><a href="#views">3-D views of the part</a> below the figures')
    if figures:
        out.append("<h2>Figures</h2>")
    for fig in figures:
        out.append(
            f"<figure><figcaption><b>{e(fig.title)}</b>"
            + (f" \u2013 {e(fig.caption)}" if fig.caption else "")
            + f'</figcaption><img alt="{e(fig.title)}" src="{png_data_uri(fig.png)}"></figure>'
        )
    if views:
        from scaffold.io.viewer3d import views_html

        out.append('<h2 id="views">3-D views</h2>')
        out.append(views_html(views))
    if files:
        out.append('<h2>Files</h2><table class="files">')
        out.extend(f"<tr><td>{e(what)}</td><td>{e(str(path))}</td></tr>" for what, path in files)
        out.append("</table>")
    if recipe is not None:
        out.append("<h2>Resolved recipe (re-run with <code>scaffold run recipe.toml</code>)</h2>")
        out.append(f"<pre>{e(recipe)}</pre>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def write_html(path: str | os.PathLike, text: str) -> Path:
    """Write the HTML page atomically."""
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return Path(path)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    plt = _pyplot()
    try:
        with atomic_write(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def mesh_sections(mesh, heights) -> list:
    """The solid regions of a closed mesh cut by horizontal planes.

    Parameters
    ----------
    mesh : scaffold.geometry.mesh.Mesh or trimesh.Trimesh
        Vertices (x, y, z) [mm].
    heights : sequence of float [mm]
        z of each plane.

    Returns
    -------
    list of shapely geometry
        Per height, the solid (x, y) region: loops combined even-odd, so a loop inside a loop is
        a hole; empty where the plane misses the mesh.
    """
    import functools

    import shapely

    tm = mesh.to_trimesh() if hasattr(mesh, "to_trimesh") else mesh
    out = []
    for z in heights:
        section = tm.section(plane_origin=[0.0, 0.0, float(z)], plane_normal=[0.0, 0.0, 1.0])
        if section is None:
            out.append(shapely.Polygon())
            continue
        planar, _ = section.to_2D(to_2D=np.eye(4))  # keep x, y as they are
        loops = [shapely.Polygon(xy).buffer(0) for xy in planar.discrete if len(xy) >= 4]
        out.append(functools.reduce(shapely.symmetric_difference, loops, shapely.Polygon()))
    return out


def write_sections_figure(mesh, path: str | os.PathLike, *, fractions=(0.25, 0.5, 0.75)) -> Path:
    """Cross-sections of a closed mesh at heights (fractions of its z extent), solid filled.

    Parameters
    ----------
    mesh : scaffold.geometry.mesh.Mesh
        Vertices (x, y, z) [mm].
    path : path-like
        The PNG to write.
    fractions : tuple of float
        Section heights as fractions of the mesh's z range.
    """
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    plt = _pyplot()
    tm = mesh.to_trimesh()
    zmin, zmax = (float(v) for v in tm.bounds[:, 2])
    (x0, y0), (x1, y1) = tm.bounds[0, :2], tm.bounds[1, :2]
    heights = [zmin + f * (zmax - zmin) for f in fractions]
    regions = mesh_sections(tm, heights)
    fig, axes = plt.subplots(1, len(heights), figsize=(4.2 * len(heights), 4.4), squeeze=False)
    for ax, z, region in zip(axes[0], heights, regions, strict=True):
        for poly in getattr(region, "geoms", [region]):
            if poly.is_empty or poly.geom_type != "Polygon":
                continue
            verts, codes = [], []
            for ring in (poly.exterior, *poly.interiors):
                xy = np.asarray(ring.coords)
                verts.extend(xy.tolist())
                codes.extend(
                    [MplPath.MOVETO] + [MplPath.LINETO] * (len(xy) - 2) + [MplPath.CLOSEPOLY]
                )
            patch = PathPatch(MplPath(verts, codes), facecolor="#3b6fb6", edgecolor="#1d3b66")
            patch.set_linewidth(0.4)
            ax.add_patch(patch)
        box = (x1 - x0) * (y1 - y0)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_title(f"z = {z:.2f} mm: solid {region.area / box:.2f} of the section")
    fig.suptitle("scaffold cross-sections (solid blue)")
    return _save(fig, Path(path))


def write_agreement_figure(
    series: list[tuple[str, np.ndarray, np.ndarray]], path: str | os.PathLike
) -> Path:
    """Achieved against target porosity per region, one marker series per stage.

    Parameters
    ----------
    series : list of (label, target (N,) float, achieved (N,) float)
        Void fractions.
    path : path-like
        The PNG to write.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    lo, hi = 1.0, 0.0
    for (label, target, achieved), marker in zip(series, "os^D", strict=False):
        t, a = np.asarray(target, float), np.asarray(achieved, float)
        ok = np.isfinite(t) & np.isfinite(a)
        if not ok.any():
            continue
        ax.plot(t[ok], a[ok], marker, ms=6, alpha=0.75, label=f"{label} ({ok.sum()} regions)")
        lo, hi = min(lo, t[ok].min(), a[ok].min()), max(hi, t[ok].max(), a[ok].max())
    if hi < lo:
        lo, hi = 0.0, 1.0
    pad = 0.05 * max(hi - lo, 0.1)
    ax.plot(
        [lo - pad, hi + pad],
        [lo - pad, hi + pad],
        "-",
        color="0.6",
        lw=1,
        label="achieved = target",
    )
    ax.set_xlim(lo - pad, hi + pad)
    ax.set_ylim(lo - pad, hi + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("target porosity (void fraction)")
    ax.set_ylabel("achieved porosity")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("achieved vs target, per region")
    return _save(fig, Path(path))
