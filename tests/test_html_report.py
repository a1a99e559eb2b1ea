"""The one-page HTML report: escaping, embedded PNGs, cross-section areas, and a real browser."""

import base64
import io
import math
import re
import shutil
import subprocess

import numpy as np
import pytest

from scaffold.io.html_report import (
    Figure,
    Table,
    format_cell,
    mesh_sections,
    png_data_uri,
    render_html,
    write_html,
)


def _red_square_png() -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(4, 3), dpi=100)
    fig.patch.set_facecolor((1.0, 0.0, 0.0))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", facecolor=fig.get_facecolor())
    plt.close(fig)
    return buf.getvalue()


def _page(png: bytes) -> str:
    return render_html(
        title="run <script>alert(1)</script>",
        subtitle="lengths in mm",
        key_numbers=[("porosity", "0.700"), ("watertight", "yes")],
        tables=[
            Table(
                title="achieved vs target",
                headers=["region", "target", "achieved"],
                rows=[[0, 0.7, 0.69876], [1, None, float("nan")]],
                note="a & b",
            )
        ],
        figures=[Figure(title="red", png=png, caption="a red square")],
        files=[("mesh", "out/gyroid.stl")],
        recipe='surface = "gyroid"\n',
    )


def test_page_is_self_contained_and_escaped():
    png = _red_square_png()
    text = _page(png)
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert "a &amp; b" in text
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(uris) == 1 and base64.b64decode(uris[0]) == png
    assert "0.6988" in text  # 4 significant digits
    assert "surface = &quot;gyroid&quot;" in text


def test_format_cell_and_png_check(tmp_path):
    assert format_cell(None) == format_cell(float("nan")) == "\u2013"
    assert format_cell(True) == "yes" and format_cell(False) == "NO"
    assert format_cell(np.float32(0.123456)) == "0.1235"
    (tmp_path / "x.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="must be a PNG"):
        png_data_uri(tmp_path / "x.png")


def test_mesh_sections_of_an_annulus_have_its_area():
    """A tube R = 3, r = 1.5 mm: every section is an annulus of area pi (R^2 - r^2)."""
    import trimesh

    tube = trimesh.creation.annulus(r_min=1.5, r_max=3.0, height=4.0, sections=256)
    regions = mesh_sections(tube, [-1.0, 0.0, 1.5, 10.0])
    exact = math.pi * (3.0**2 - 1.5**2)
    for region in regions[:3]:
        assert region.area == pytest.approx(exact, rel=2e-3)  # 256-gon vs circle: 1e-4
        assert len(region.interiors) == 1  # the bore is a hole, not solid
    assert regions[3].is_empty


def test_sections_figure(tmp_path):
    import trimesh

    from scaffold.geometry.mesh import Mesh
    from scaffold.io.html_report import write_sections_figure

    box = trimesh.creation.box(extents=(2.0, 3.0, 4.0))
    mesh = Mesh(np.asarray(box.vertices, np.float32), np.asarray(box.faces, np.int32))
    path = write_sections_figure(mesh, tmp_path / "s.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(page, folder):
    """Render ``page`` in headless chromium; the screenshot as an (H, W, 3) int array."""
    from PIL import Image

    shot = folder / "shot.png"
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={folder / 'profile'}",
        f"--screenshot={shot}",
        "--window-size=1200,2000",
        page.resolve().as_uri(),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    assert shot.is_file()
    return np.asarray(Image.open(shot).convert("RGB")).astype(int)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")
def test_renders_in_headless_chromium(tmp_path):
    """Debian's chromium renders the page: the screenshot is not blank and shows the figure."""
    page = write_html(tmp_path / "report.html", _page(_red_square_png()))
    img = screenshot(page, tmp_path)
    assert img.shape[:2] == (2000, 1200)
    assert img.std() > 10  # not blank
    dark = (img.sum(axis=2) < 200).mean()
    assert dark > 0.001  # text was drawn
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert red.sum() > 0.5 * 400 * 300 * 0.8  # the embedded red figure is on screen
