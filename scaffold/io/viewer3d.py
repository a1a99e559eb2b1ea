"""Interactive 3-D views inside the one HTML report: a small hand-written WebGL viewer, no network.

Two kinds of view, each a ``<canvas>`` with its data embedded in the page:

* ``'mesh'`` -- the scaffold, decimated (:func:`decimate`) to a size a browser holds easily;
  vertices are quantised to 16 bits over the bounding box (1/65535 of an edge: a 10 mm part
  to 0.15 um) and shaded by vertex normals computed in the page;
* ``'lines'`` -- toolpath layers as coloured line segments (depositions; travels grey), with a
  slider for how many layers are shown.

Drag to turn, wheel (or pinch) to zoom, double-click to reset. The viewer needs WebGL (any
current browser; software rendering will do); without it the canvas says so. Each canvas's
``data-state`` becomes ``'drawn'`` after the first frame (``'no-webgl'`` or ``'error: ...'``
otherwise): what the browser test waits for.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass

import numpy as np

MAX_TRIANGLES = 60_000
"""Default triangle budget of a mesh view (about 0.6 MB of page)."""


@dataclass(frozen=True, kw_only=True)
class View3D:
    """One 3-D view of the report.

    Attributes
    ----------
    title : str
    kind : {'mesh', 'lines'}
    data : dict
        JSON-ready payload read by the page's viewer (arrays as base64).
    caption : str
    """

    title: str
    kind: str
    data: dict
    caption: str = ""


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def decimate(vertices, faces, *, max_triangles: int = MAX_TRIANGLES):
    """Fewer triangles by vertex clustering: vertices in one cube of a grid are merged.

    The cube edge starts where the surface would hold about ``max_triangles / 2`` vertices and
    grows by 25 % until at most ``max_triangles`` remain. Triangles whose corners merge are
    dropped; a merged vertex sits at the mean of its cluster. The shape is kept to about one
    cube edge (the view's resolution), not its topology.

    Parameters
    ----------
    vertices : (V, 3) float [mm]
    faces : (F, 3) int
    max_triangles : int

    Returns
    -------
    vertices : (V', 3) float32 [mm]
    faces : (F', 3) uint32
    cell : float [mm]
        The cube edge used (0 where nothing was merged).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if max_triangles < 1:
        raise ValueError(f"max_triangles must be at least 1, got {max_triangles}")
    if len(f) <= max_triangles:
        return v.astype(np.float32), f.astype(np.uint32), 0.0
    t = v[f]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
    cell = float(np.sqrt(max(area, 1e-12) / (max_triangles / 2)))
    lo = v.min(axis=0)
    while True:
        key = np.floor((v - lo) / cell).astype(np.int64)
        _, cluster, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        cluster = cluster.ravel()
        g = cluster[f]
        keep = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
        g = g[keep]
        g = np.unique(g, axis=0) if len(g) else g
        if len(g) <= max_triangles:
            break
        cell *= 1.25
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, cluster, v)
    merged = sums / counts[:, None]
    used, remap = np.unique(g, return_inverse=True)
    return merged[used].astype(np.float32), remap.reshape(-1, 3).astype(np.uint32), cell


def mesh_view(mesh, *, title: str = "scaffold", max_triangles: int = MAX_TRIANGLES) -> View3D:
    """A mesh view of ``mesh`` (anything with ``vertices`` (V, 3) [mm] and ``faces``)."""
    verts, faces, cell = decimate(mesh.vertices, mesh.faces, max_triangles=max_triangles)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    q = np.round((verts - lo) / span * 65535).astype("<u2")
    caption = (
        f"{len(faces):,} of {len(mesh.faces):,} triangles"
        + (f" (vertices merged within {cell:.3g} mm)" if cell else "")
        + "; drag to turn, wheel to zoom, double-click to reset"
    )
    return View3D(
        title=title,
        kind="mesh",
        caption=caption,
        data={
            "lo": [float(x) for x in lo],
            "span": [float(x) for x in span],
            "positions": _b64(q),
            "indices": _b64(faces.astype("<u4")),
            "count": int(faces.size),
        },
    )


LAYER_COLOURS = ((11, 61, 145), (192, 57, 43), (39, 174, 96), (142, 68, 173), (211, 84, 0))
"""Deposition colours, cycled by layer (travels are grey)."""


def toolpath_view(plan, *, title: str = "toolpath layers", travels: bool = True) -> View3D:
    """A lines view of a toolpath: a :class:`~scaffold.printer.toolpath.Toolpath` or its JSON
    plan (:func:`scaffold.io.toolpath.toolpath_document`), layer by layer."""
    if not isinstance(plan, dict):
        from scaffold.io.toolpath import toolpath_document

        plan = toolpath_document(plan)
    points, colours, ends = [], [], []
    total = 0
    for i, layer in enumerate(plan["layers"]):
        colour = LAYER_COLOURS[i % len(LAYER_COLOURS)]
        for path in layer["paths"]:
            open_ = path.get("valve") == "open"
            if not open_ and not travels:
                continue
            p = np.asarray(path["points"], dtype=np.float32)
            if len(p) < 2:
                continue
            seg = np.repeat(p, 2, axis=0)[1:-1]  # (k0 k1) (k1 k2) ...
            points.append(seg)
            rgb = colour if open_ else (170, 170, 170)
            colours.append(np.tile(np.asarray(rgb, np.uint8), (len(seg), 1)))
            total += len(seg)
        ends.append(total)
    if not points:
        raise ValueError("the toolpath has no path to show")
    xyz = np.concatenate(points)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    return View3D(
        title=title,
        kind="lines",
        caption=f"{len(plan['layers'])} layers, {total // 2:,} segments (travels grey); "
        "the slider shows the first N layers",
        data={
            "lo": [float(x) for x in lo],
            "span": [float(x) for x in np.maximum(hi - lo, 1e-9)],
            "positions": _b64(xyz.astype("<f4")),
            "colours": _b64(np.concatenate(colours)),
            "layer_ends": ends,
        },
    )


_VIEWER_JS = r"""
(function () {
  "use strict";
  function bytes(s) {
    var b = atob(s), u = new Uint8Array(b.length);
    for (var i = 0; i < b.length; i++) u[i] = b.charCodeAt(i);
    return u.buffer;
  }
  function mul(a, b) {  // column-major 4x4
    var o = new Float32Array(16);
    for (var c = 0; c < 4; c++) for (var r = 0; r < 4; r++) {
      var s = 0;
      for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  }
  function rotX(t) { var c = Math.cos(t), s = Math.sin(t);
    return new Float32Array([1, 0, 0, 0, 0, c, s, 0, 0, -s, c, 0, 0, 0, 0, 1]); }
  function rotZ(t) { var c = Math.cos(t), s = Math.sin(t);
    return new Float32Array([c, s, 0, 0, -s, c, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]); }
  function shift(x, y, z) {
    return new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, x, y, z, 1]); }
  function perspective(fov, aspect, near, far) {
    var f = 1 / Math.tan(fov / 2), d = near - far;
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / d, -1,
                             0, 0, 2 * far * near / d, 0]);
  }
  function program(gl, vs, fs) {
    function sh(type, src) {
      var s = gl.createShader(type);
      gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    }
    var p = gl.createProgram();
    gl.attachShader(p, sh(gl.VERTEX_SHADER, vs));
    gl.attachShader(p, sh(gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }
  var MESH_VS = "attribute vec3 p; attribute vec3 n; uniform mat4 mvp; uniform mat4 rot;" +
    "uniform vec3 lo; uniform vec3 span; varying vec3 vn;" +
    "void main() { gl_Position = mvp * vec4(lo + p * span, 1.0);" +
    " vn = (rot * vec4(n, 0.0)).xyz; }";
  var MESH_FS = "precision mediump float; varying vec3 vn;" +
    "void main() { vec3 l = normalize(vec3(0.35, 0.45, 1.0));" +
    " float d = abs(dot(normalize(vn), l));" +
    " gl_FragColor = vec4(vec3(0.23, 0.44, 0.71) * (0.3 + 0.7 * d) + 0.08 * pow(d, 24.0), 1.0); }";
  var LINE_VS = "attribute vec3 p; attribute vec3 c; uniform mat4 mvp; varying vec3 vc;" +
    "void main() { gl_Position = mvp * vec4(p, 1.0); vc = c; }";
  var LINE_FS = "precision mediump float; varying vec3 vc;" +
    "void main() { gl_FragColor = vec4(vc, 1.0); }";

  function normals(pos, idx, lo, span) {
    var n = new Float32Array(pos.length), v = new Float32Array(pos.length);
    for (var i = 0; i < pos.length; i++) v[i] = lo[i % 3] + pos[i] / 65535 * span[i % 3];
    for (var t = 0; t < idx.length; t += 3) {
      var a = idx[t] * 3, b = idx[t + 1] * 3, c = idx[t + 2] * 3;
      var ux = v[b] - v[a], uy = v[b + 1] - v[a + 1], uz = v[b + 2] - v[a + 2];
      var wx = v[c] - v[a], wy = v[c + 1] - v[a + 1], wz = v[c + 2] - v[a + 2];
      var nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
      for (var k = 0; k < 3; k++) { var j = idx[t + k] * 3;
        n[j] += nx; n[j + 1] += ny; n[j + 2] += nz; }
    }
    return n;
  }

  function view(canvas, spec) {
    var gl = canvas.getContext("webgl2", {preserveDrawingBuffer: true, antialias: true}) ||
             canvas.getContext("webgl", {preserveDrawingBuffer: true, antialias: true});
    if (!gl) { canvas.dataset.state = "no-webgl"; canvas.nextElementSibling.textContent =
      "This browser has no WebGL: the 3-D view cannot be shown."; return; }
    var isGL2 = typeof WebGL2RenderingContext !== "undefined" &&
                gl instanceof WebGL2RenderingContext;
    var d = spec.data, draw;
    var centre = [0, 1, 2].map(function (i) { return d.lo[i] + d.span[i] / 2; });
    var radius = Math.sqrt(d.span[0] * d.span[0] + d.span[1] * d.span[1] +
                           d.span[2] * d.span[2]) / 2;
    var cam = {yaw: -0.6, pitch: -1.0, dist: 3.3 * radius};
    var home = {yaw: cam.yaw, pitch: cam.pitch, dist: cam.dist};
    function matrices() {
      var aspect = canvas.width / canvas.height;
      var rot = mul(rotX(cam.pitch), rotZ(cam.yaw));
      var mv = mul(shift(0, 0, -cam.dist),
                   mul(rot, shift(-centre[0], -centre[1], -centre[2])));
      return {mvp: mul(perspective(0.7, aspect, cam.dist / 100, cam.dist * 4), mv), rot: rot};
    }
    if (spec.kind === "mesh") {
      if (!isGL2 && !gl.getExtension("OES_element_index_uint")) throw new Error("no uint index");
      var prog = program(gl, MESH_VS, MESH_FS);
      var pos = new Uint16Array(bytes(d.positions)), idx = new Uint32Array(bytes(d.indices));
      var pb = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, pb);
      gl.bufferData(gl.ARRAY_BUFFER, pos, gl.STATIC_DRAW);
      var nb = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, nb);
      gl.bufferData(gl.ARRAY_BUFFER, normals(pos, idx, d.lo, d.span), gl.STATIC_DRAW);
      var ib = gl.createBuffer(); gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, idx, gl.STATIC_DRAW);
      var lp = gl.getAttribLocation(prog, "p"), ln = gl.getAttribLocation(prog, "n");
      draw = function (m) {
        gl.useProgram(prog);
        gl.bindBuffer(gl.ARRAY_BUFFER, pb); gl.enableVertexAttribArray(lp);
        gl.vertexAttribPointer(lp, 3, gl.UNSIGNED_SHORT, true, 0, 0);
        gl.bindBuffer(gl.ARRAY_BUFFER, nb); gl.enableVertexAttribArray(ln);
        gl.vertexAttribPointer(ln, 3, gl.FLOAT, false, 0, 0);
        gl.uniformMatrix4fv(gl.getUniformLocation(prog, "mvp"), false, m.mvp);
        gl.uniformMatrix4fv(gl.getUniformLocation(prog, "rot"), false, m.rot);
        gl.uniform3fv(gl.getUniformLocation(prog, "lo"), d.lo);
        gl.uniform3fv(gl.getUniformLocation(prog, "span"), d.span);
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
        gl.drawElements(gl.TRIANGLES, d.count, gl.UNSIGNED_INT, 0);
      };
    } else {
      var lprog = program(gl, LINE_VS, LINE_FS);
      var lpos = new Float32Array(bytes(d.positions)), col = new Uint8Array(bytes(d.colours));
      var lb = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, lb);
      gl.bufferData(gl.ARRAY_BUFFER, lpos, gl.STATIC_DRAW);
      var cb = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, cb);
      gl.bufferData(gl.ARRAY_BUFFER, col, gl.STATIC_DRAW);
      var ap = gl.getAttribLocation(lprog, "p"), ac = gl.getAttribLocation(lprog, "c");
      var slider = canvas.parentNode.querySelector("input[type=range]");
      var label = canvas.parentNode.querySelector(".layers");
      slider.max = d.layer_ends.length; slider.value = d.layer_ends.length;
      draw = function (m) {
        var shown = Math.max(1, parseInt(slider.value, 10));
        label.textContent = shown + " of " + d.layer_ends.length + " layers";
        gl.useProgram(lprog);
        gl.bindBuffer(gl.ARRAY_BUFFER, lb); gl.enableVertexAttribArray(ap);
        gl.vertexAttribPointer(ap, 3, gl.FLOAT, false, 0, 0);
        gl.bindBuffer(gl.ARRAY_BUFFER, cb); gl.enableVertexAttribArray(ac);
        gl.vertexAttribPointer(ac, 3, gl.UNSIGNED_BYTE, true, 0, 0);
        gl.uniformMatrix4fv(gl.getUniformLocation(lprog, "mvp"), false, m.mvp);
        gl.drawArrays(gl.LINES, 0, d.layer_ends[shown - 1]);
      };
      slider.addEventListener("input", function () { frame(); });
    }
    function frame() {
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(0.97, 0.98, 0.99, 1); gl.enable(gl.DEPTH_TEST);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      draw(matrices());
      canvas.dataset.state = "drawn";
    }
    var drag = null;
    canvas.addEventListener("pointerdown", function (e) {
      drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
    canvas.addEventListener("pointerup", function () { drag = null; });
    canvas.addEventListener("pointermove", function (e) {
      if (!drag) return;
      cam.yaw += (e.clientX - drag[0]) * 0.01;
      cam.pitch = Math.max(-3.1, Math.min(0, cam.pitch + (e.clientY - drag[1]) * 0.01));
      drag = [e.clientX, e.clientY]; frame(); });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault(); cam.dist *= Math.exp(e.deltaY * 0.001); frame(); }, {passive: false});
    canvas.addEventListener("dblclick", function () {
      cam.yaw = home.yaw; cam.pitch = home.pitch; cam.dist = home.dist; frame(); });
    frame();
  }
  var canvases = document.querySelectorAll("canvas.scaffold-view");
  for (var i = 0; i < canvases.length; i++) {
    var c = canvases[i];
    try { view(c, JSON.parse(document.getElementById(c.dataset.spec).textContent)); }
    catch (err) { c.dataset.state = "error: " + err.message;
      c.nextElementSibling.textContent = "3-D view failed: " + err.message; }
  }
})();
"""

_VIEW_STYLE = (
    ".view3d { display: inline-block; margin: 8px 16px 16px 0; vertical-align: top; }\n"
    ".view3d canvas { border: 1px solid #cfd6e3; border-radius: 4px; touch-action: none;"
    " cursor: grab; }\n"
    ".view3d .msg { font-size: 12px; color: #a33; }\n"
    ".view3d label { font-size: 12px; color: #3c4558; }\n"
)


def views_html(views, *, width: int = 540, height: int = 420) -> str:
    """The HTML of ``views``: one canvas each, the data as JSON, and the viewer script once.

    Returns
    -------
    str
        Empty for no views.
    """
    if not views:
        return ""
    e = html.escape
    out = [f"<style>{_VIEW_STYLE}</style>"]
    for i, v in enumerate(views):
        if v.kind not in ("mesh", "lines"):
            raise ValueError(f"unknown view kind {v.kind!r}; valid: mesh, lines")
        spec = json.dumps({"kind": v.kind, "data": v.data}, separators=(",", ":"))
        spec = spec.replace("</", "<\\/")
        slider = (
            '<br><label>layers <input type="range" min="1" value="1"> '
            '<span class="layers"></span></label>'
            if v.kind == "lines"
            else ""
        )
        out.append(
            f'<div class="view3d"><b>{e(v.title)}</b><br>'
            f'<canvas class="scaffold-view" id="view3d-{i}" width="{width}" height="{height}" '
            f'data-spec="view3d-spec-{i}" data-state="loading"></canvas>'
            f'<div class="msg"></div>'
            f'<div class="note">{e(v.caption)}</div>{slider}'
            f'<script type="application/json" id="view3d-spec-{i}">{spec}</script></div>'
        )
    out.append(f"<script>{_VIEWER_JS}</script>")
    return "\n".join(out)
