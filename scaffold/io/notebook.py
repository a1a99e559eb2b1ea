"""Small HTML cards for results in Jupyter (``_repr_html_``): a table and one small figure.

Figures are inline (an SVG drawing, or a PNG as a ``data:`` URI), so a saved notebook shows them
without the package. Each card is a ``<div>`` with no script and no external reference.
"""

from __future__ import annotations

import base64
import html
import io

import numpy as np

from scaffold.io.html_report import format_cell

FIGURE_PX = 220
"""Longest side of a card's figure, CSS pixels."""


def card(title: str, rows: list[tuple[str, object]], figure: str = "", note: str = "") -> str:
    """A result card: a title, a two-column table of (what, value) rows, and a figure.

    Parameters
    ----------
    title : str
    rows : list of (str, value)
        Values are formatted by :func:`scaffold.io.html_report.format_cell`.
    figure : str
        HTML of the figure (:func:`svg_polygons`, :func:`svg_polylines`, :func:`png_img`).
    note : str

    Returns
    -------
    str
    """
    e = html.escape
    table = "".join(
        f'<tr><td style="text-align:left;padding:1px 8px">{e(str(k))}</td>'
        f'<td style="text-align:right;padding:1px 8px">{e(format_cell(v))}</td></tr>'
        for k, v in rows
    )
    side = f'<div style="flex:0 0 auto">{figure}</div>' if figure else ""
    foot = f'<div style="font-size:11px;color:#5a6478">{e(note)}</div>' if note else ""
    return (
        '<div class="scaffold-card" style="display:flex;gap:16px;align-items:flex-start;'
        'font-family:system-ui,sans-serif;font-size:13px">'
        f'<div><b style="font-size:14px">{e(title)}</b>'
        f'<table style="border-collapse:collapse;margin-top:4px">{table}</table>{foot}</div>'
        f"{side}</div>"
    )


def _viewbox(xy: np.ndarray, pad: float) -> tuple[float, float, float, float]:
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = max(float((hi - lo).max()), 1e-9)
    return float(lo[0]) - pad * span, float(lo[1]) - pad * span, span * (1 + 2 * pad), span


def _svg(inner: str, box, caption: str) -> str:
    x0, y0, w, h = box
    # y up, as the plots of the rest of the package: flip inside a group
    return (
        f'<figure style="margin:0"><svg xmlns="http://www.w3.org/2000/svg" width="{FIGURE_PX}" '
        f'height="{FIGURE_PX}" viewBox="{x0:.4g} {-(y0 + h):.4g} {w:.4g} {w:.4g}" '
        f'style="border:1px solid #e1e5ee;background:#fff"><g transform="scale(1,-1)">{inner}'
        f'</g></svg><figcaption style="font-size:11px;color:#3c4558">{html.escape(caption)}'
        "</figcaption></figure>"
    )


def svg_polygons(geometry, caption: str) -> str:
    """A shapely (multi)polygon filled (holes left open), as an inline SVG figure."""
    polys = [g for g in getattr(geometry, "geoms", [geometry]) if g.geom_type == "Polygon"]
    polys = [p for p in polys if not p.is_empty]
    if not polys:
        return ""
    rings, every = [], []
    for poly in polys:
        for ring in (poly.exterior, *poly.interiors):
            xy = np.asarray(ring.coords)
            every.append(xy)
            rings.append("M" + " L".join(f"{x:.4g},{y:.4g}" for x, y in xy) + " Z")
    box = _viewbox(np.concatenate(every), 0.03)
    path = (
        f'<path d="{" ".join(rings)}" fill="#3b6fb6" fill-rule="evenodd" stroke="#1d3b66" '
        f'stroke-width="{box[2] / 400:.3g}"/>'
    )
    return _svg(path, box, caption)


def svg_polylines(lines: list[tuple[np.ndarray, str]], caption: str) -> str:
    """Polylines ``(points (N, 2) [mm], colour)`` as an inline SVG figure."""
    lines = [(np.asarray(p, float), c) for p, c in lines if len(p) >= 2]
    if not lines:
        return ""
    box = _viewbox(np.concatenate([p for p, _ in lines]), 0.03)
    width = box[2] / 300
    inner = "".join(
        f'<polyline points="{" ".join(f"{x:.4g},{y:.4g}" for x, y in p)}" fill="none" '
        f'stroke="{c}" stroke-width="{width:.3g}"/>'
        for p, c in lines
    )
    return _svg(inner, box, caption)


def png_img(rgb: np.ndarray, caption: str) -> str:
    """An (H, W, 3) uint8 image, shrunk to :data:`FIGURE_PX`, as an inline PNG figure."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8))
    img.thumbnail((FIGURE_PX, FIGURE_PX))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    uri = "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
    return (
        f'<figure style="margin:0"><img src="{uri}" alt="{html.escape(caption)}" '
        f'style="border:1px solid #e1e5ee;image-rendering:pixelated;width:{FIGURE_PX}px">'
        f'<figcaption style="font-size:11px;color:#3c4558">{html.escape(caption)}'
        "</figcaption></figure>"
    )


def colour_map(values: np.ndarray, *, name: str = "viridis", lo=None, hi=None) -> np.ndarray:
    """(H, W) floats to (H, W, 3) uint8 through a matplotlib colormap; NaN white.

    The image is flipped vertically so row 0 (y = 0) is at the bottom, as in the figures.
    """
    import matplotlib

    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    lo = float(np.nanmin(v[finite])) if lo is None and finite.any() else (lo or 0.0)
    hi = float(np.nanmax(v[finite])) if hi is None and finite.any() else (hi or 1.0)
    t = np.clip((v - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    rgb = (matplotlib.colormaps[name](np.where(finite, t, 0.0))[..., :3] * 255).astype(np.uint8)
    rgb[~finite] = 255
    return rgb[::-1]
