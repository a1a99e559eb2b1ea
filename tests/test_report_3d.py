"""3-D views in the HTML report and GLB export: the decimation, the embedded data, the binary
glTF read back by trimesh, and the page in a real headless Chromium with software WebGL (the
page loads, every canvas draws non-blank pixels, no console error)."""

import base64
import functools
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from scaffold.geometry.mesh import Mesh
from scaffold.io.html_report import render_html, write_html
from scaffold.io.mesh import export_mesh, glb_bytes
from scaffold.io.viewer3d import decimate, mesh_view, toolpath_view


def _browser_script() -> Path:
    """``$HEADLESS_BROWSER_SCRIPT``, else ``shared/tools/headless-browser.sh`` beside the
    checkout or beside any folder above it."""
    env = os.environ.get("HEADLESS_BROWSER_SCRIPT")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parents[1]
    for folder in here.parents:
        candidate = folder / "shared" / "tools" / "headless-browser.sh"
        if candidate.is_file():
            return candidate
    return here.parent / "shared" / "tools" / "headless-browser.sh"


BROWSER_SCRIPT = _browser_script()
LAUNCH_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--headless=new"]


def _sphere(subdivisions=5, radius=3.0):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.int64))


def test_decimation_keeps_the_shape_within_its_cell():
    sphere = _sphere()  # 20,480 triangles
    verts, faces, cell = decimate(sphere.vertices, sphere.faces, max_triangles=2000)
    assert 500 < len(faces) <= 2000 and cell > 0
    r = np.linalg.norm(verts, axis=1)
    assert np.abs(r - 3.0).max() < cell  # merged vertices stay within a cell of the surface
    assert faces.max() < len(verts) and len(np.unique(faces)) == len(verts)
    same = decimate(sphere.vertices, sphere.faces, max_triangles=10**6)
    np.testing.assert_array_equal(same[1], sphere.faces)  # under budget: untouched
    with pytest.raises(ValueError, match="at least 1"):
        decimate(sphere.vertices, sphere.faces, max_triangles=0)


def test_mesh_view_data_decode_to_the_mesh():
    sphere = _sphere(3)
    view = mesh_view(sphere, max_triangles=10**6)
    d = view.data
    q = np.frombuffer(base64.b64decode(d["positions"]), "<u2").reshape(-1, 3)
    xyz = np.asarray(d["lo"]) + q / 65535.0 * np.asarray(d["span"])
    np.testing.assert_allclose(xyz, sphere.vertices, atol=6.0 / 65535)
    idx = np.frombuffer(base64.b64decode(d["indices"]), "<u4")
    np.testing.assert_array_equal(idx, sphere.faces.ravel())
    assert d["count"] == sphere.faces.size


def _plan():
    """A two-layer plan (the JSON toolpath layout) of two zigzags and a travel."""

    def layer(i, z):
        a = [[0, 0, z], [10, 0, z], [10, 2, z], [0, 2, z]]
        b = [[0, 5, z], [10, 5, z]]
        if i % 2:
            a, b = [p[1::-1] + [z] for p in a], [p[1::-1] + [z] for p in b]
        return {
            "index": i,
            "z_mm": z,
            "paths": [
                {"valve": "open", "points": a},
                {"valve": "closed", "points": [a[-1], b[0]]},
                {"valve": "open", "points": b},
            ],
        }

    return {"layers": [layer(0, 0.2), layer(1, 0.4)]}


def test_toolpath_view_has_every_segment_by_layer():
    view = toolpath_view(_plan())
    d = view.data
    xyz = np.frombuffer(base64.b64decode(d["positions"]), "<f4").reshape(-1, 3)
    # per layer: 3 + 1 + 1 segments, two vertices each
    assert d["layer_ends"] == [10, 20] and len(xyz) == 20
    np.testing.assert_allclose(xyz[:2], [[0, 0, 0.2], [10, 0, 0.2]])
    rgb = np.frombuffer(base64.b64decode(d["colours"]), np.uint8).reshape(-1, 3)
    assert (rgb[6] == 170).all()  # the travel is grey
    assert len(toolpath_view(_plan(), travels=False).data["layer_ends"]) == 2


def test_glb_is_binary_gltf_in_metres(tmp_path):
    sphere = _sphere(2)
    data = glb_bytes(sphere)
    magic, version, length = np.frombuffer(data[:12], "<u4")
    assert magic == 0x46546C67 and version == 2 and length == len(data) and length % 4 == 0
    size = int(np.frombuffer(data[12:16], "<u4")[0])
    doc = json.loads(data[20 : 20 + size])
    assert doc["asset"]["version"] == "2.0" and doc["nodes"][0]["scale"] == [0.001] * 3
    path = export_mesh(sphere, tmp_path / "s.glb")
    scene = trimesh.load(path)
    (geom,) = scene.geometry.values()  # stored in mm, exactly
    np.testing.assert_array_equal(np.asarray(geom.vertices, np.float32), sphere.vertices)
    np.testing.assert_array_equal(geom.faces, sphere.faces)
    placed = trimesh.load(path, force="mesh")  # the node's scale applied: metres
    assert placed.extents == pytest.approx(geom.extents * 1e-3)


@functools.cache
def _browser_path() -> str | None:
    """The headless Chromium's path, or None where the script cannot give one (no node)."""
    try:  # a first call may install the browser with npm: give up if that hangs (no network)
        proc = subprocess.run(
            ["bash", str(BROWSER_SCRIPT)], capture_output=True, text=True, timeout=180
        )
    except subprocess.TimeoutExpired:
        return None
    out = proc.stdout.strip().splitlines()
    return out[-1] if proc.returncode == 0 and out else None


def _browser() -> str:
    if not BROWSER_SCRIPT.is_file():
        pytest.skip(f"{BROWSER_SCRIPT} is missing")
    pytest.importorskip("playwright")
    exe = _browser_path()
    if exe is None:
        pytest.skip(f"no headless browser: {BROWSER_SCRIPT.name} failed (is node installed?)")
    return exe


def load_in_browser(page_path: Path, folder: Path, *, slider: int | None = None):
    """Open ``page_path``; the canvases' states, their screenshots (H, W, 3) and the errors."""
    from PIL import Image
    from playwright.sync_api import sync_playwright

    exe = _browser()
    errors = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=LAUNCH_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on("console", lambda m: m.type in ("error", "warning") and errors.append(m.text))
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: errors.append(f"request {r.url}"))
            requests = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(page_path.resolve().as_uri())
            page.wait_for_function(
                "[...document.querySelectorAll('canvas.scaffold-view')]"
                ".every(c => c.dataset.state !== 'loading')",
                timeout=60_000,
            )
            states = page.eval_on_selector_all(
                "canvas.scaffold-view", "cs => cs.map(c => c.dataset.state)"
            )
            shots = []
            for i, canvas in enumerate(page.query_selector_all("canvas.scaffold-view")):
                canvas.scroll_into_view_if_needed()
                canvas.screenshot(path=folder / f"view{i}.png")
                shots.append(np.asarray(Image.open(folder / f"view{i}.png").convert("RGB")))
            if slider is not None:
                page.fill("input[type=range]", str(slider))
                page.dispatch_event("input[type=range]", "input")
                canvas = page.query_selector_all("canvas.scaffold-view")[-1]
                canvas.screenshot(path=folder / "slider.png")
                shots.append(np.asarray(Image.open(folder / "slider.png").convert("RGB")))
        finally:
            browser.close()
    others = [u for u in requests if not u.startswith(("file:", "data:"))]
    return states, shots, errors, others


def drawn_fraction(img: np.ndarray) -> float:
    """Share of a canvas's pixels unlike the viewer's background (0.97, 0.98, 0.99)."""
    background = np.array([247, 250, 252])
    return float((np.abs(img[2:-2, 2:-2].astype(int) - background).sum(axis=2) > 40).mean())


def test_views_render_in_headless_chromium(tmp_path):
    import scaffold

    s = scaffold.generate(box=5, grid=40, progress=False)
    page = render_html(
        title="views",
        views=[
            mesh_view(s.mesh, max_triangles=20_000),
            toolpath_view(_plan(), title="layers"),
        ],
    )
    assert "http://" not in page and "https://" not in page and "<script src" not in page
    path = write_html(tmp_path / "views.html", page)
    states, shots, errors, fetched = load_in_browser(path, tmp_path, slider=1)
    assert states == ["drawn", "drawn"]
    assert errors == [] and fetched == []
    mesh_px, lines_px, first_layer_px = (drawn_fraction(img) for img in shots)
    assert mesh_px > 0.05  # the part fills a good share of its canvas
    blue = shots[0][..., 2].astype(int) - shots[0][..., 0] > 60
    assert blue.mean() > 0.05  # shaded blue, not a blank or black frame
    assert lines_px > 0.002
    assert 0 < first_layer_px < lines_px  # the slider hides the second layer
