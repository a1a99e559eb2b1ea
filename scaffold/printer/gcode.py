"""A :class:`~scaffold.printer.toolpath.Toolpath` and a printer profile -> G-code text (pure).

The program is plain RS-274 as Marlin, Klipper, RepRapFirmware and the CELLINK dialect read it:

* a header block of ``; key: value`` comments (generator and version, profile, nozzle, design
  parameters, layer count, porosity statistics, material volume, estimated time, bounds, the
  profile's valve commands and, under ``valves``, each tool's own), ended by ``; end of header``;
* the profile's start code, the bio-ink tool (``T0``) selected and its pressure set;
* per deposition path: lift to the travel height, ``G0`` travel, ``G1`` down to the layer, the
  bio-ink's valve-open commands (``M400`` fence first, as the profile lists them), a dwell of the
  open lead, the ``G1`` deposition moves, its valve-close commands, a dwell of the close lag,
  lift;
* the cross-linker (``T1``, its own valve and pressure) per layer or once at the end (over the
  top layer), by profile, covering what was printed: at travel height, ``G1`` passes along the
  layer's deposited strands (``coverage = "strands"``) or a raster over its outline at the
  tool's ``spray_width_mm`` (``"raster"``), at the tool's own feed, its valve open only along
  each pass; then a dwell while it cross-links;
* pressure off for each tool used, every tool's valve closed, the profile's end code.

So the valve is open only on ``G1`` moves, every ``G0`` travel is valve-closed, and the program
ends with the valve closed and the pressure off. A move outside the profile's bed raises
``ValueError`` (nothing is returned).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from scaffold.printer.profiles import PrinterProfile, Tool
from scaffold.printer.toolpath import Toolpath

GCODE_SUFFIXES = (".gcode", ".gco", ".nc", ".g")


HEADER_END = "; end of header"


def _f(v: float) -> str:
    s = f"{v:.3f}"
    return "0.000" if s == "-0.000" else s


@dataclass
class _Emitter:
    """Writes commands while tracking position, time and bounds (mm, mm/min, s).

    The state is plain Python floats (``pos`` NaN until an axis is first set): a program has a
    few hundred thousand moves, and per-move NumPy calls were most of its emission time.
    """

    profile: PrinterProfile
    lines: list[str] = field(default_factory=list)
    pos: list[float] = field(default_factory=lambda: [math.nan] * 3)
    time_s: float = 0.0
    lo: list[float] = field(default_factory=lambda: [math.inf] * 3)
    hi: list[float] = field(default_factory=lambda: [-math.inf] * 3)
    feed: float = math.nan
    _valves: dict = field(default_factory=dict)
    _dwells: dict = field(default_factory=dict)

    def raw(self, *cmds: str) -> None:
        self.lines.extend(c for c in cmds if c)

    def dwell(self, seconds: float) -> None:
        if seconds > 0:
            if seconds not in self._dwells:
                self._dwells[seconds] = self.profile.fill(self.profile.dwell, ms=seconds * 1000.0)
            self.raw(self._dwells[seconds])
            self.time_s += round(seconds * 1000.0) / 1000.0

    def _outside(self, target) -> ValueError | None:
        p = self.profile
        for t, lim in zip(target, (p.bed_x, p.bed_y, p.bed_z), strict=True):
            if not math.isnan(t) and not (lim[0] - 1e-9 <= t <= lim[1] + 1e-9):
                return ValueError(
                    f"move to X{target[0]:.3f} Y{target[1]:.3f} Z{target[2]:.3f} is outside the "
                    f"bed of {p.name} (X {p.bed_x[0]:g}..{p.bed_x[1]:g}, Y {p.bed_y[0]:g}.."
                    f"{p.bed_y[1]:g}, Z {p.bed_z[0]:g}..{p.bed_z[1]:g} mm): move the part with "
                    "--at or scale it down"
                )
        return None

    def _advance(self, target: list[float], known, feed: float) -> None:
        """Time of the straight move to ``target``, then the position and the bounds."""
        pos = self.pos
        if not (math.isnan(pos[0]) or math.isnan(pos[1]) or math.isnan(pos[2])):
            dx, dy, dz = target[0] - pos[0], target[1] - pos[1], target[2] - pos[2]
            self.time_s += math.sqrt(dx * dx + dy * dy + dz * dz) / feed * 60.0
        self.pos = target
        lo, hi = self.lo, self.hi
        for i in known:  # the axes this move sets
            if target[i] < lo[i]:
                lo[i] = target[i]
            if target[i] > hi[i]:
                hi[i] = target[i]

    def move(self, code: str, *, x=None, y=None, z=None, feed: float) -> None:
        target = list(self.pos)
        words = [code]
        known = []
        for i, (axis, v) in enumerate((("X", x), ("Y", y), ("Z", z))):
            if v is None:
                continue
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"non-finite {axis} coordinate in the toolpath")
            if math.isnan(self.pos[i]) or abs(v - self.pos[i]) > 5e-4:
                words.append(f"{axis}{_f(v)}")
            target[i] = v
            known.append(i)
        if len(words) == 1:
            return
        if feed != self.feed:
            words.append(f"F{feed:g}")
            self.feed = feed
        err = self._outside(target)
        if err is not None:
            raise err
        self._advance(target, known, feed)
        self.lines.append(" ".join(words))

    def moves_xy(self, code: str, points: np.ndarray, *, feed: float) -> None:
        """``move(code, x=x, y=y, feed=feed)`` for each row ``(x, y)`` of ``points``, in order.

        In arrays, run by run: a run ends before a move that changes neither X nor Y by more
        than the 0.5 um the words resolve (``move`` drops it and the next move is measured
        from the position before it). One by one where a point is outside the bed, not
        finite, or the position is not yet known. The time is summed in the same order either
        way, so it is the same float.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        p = self.profile
        while len(pts):
            px, py, z = self.pos
            xs, ys = pts[:, 0], pts[:, 1]
            dx = np.diff(xs, prepend=px)
            dy = np.diff(ys, prepend=py)
            ok = (
                math.isfinite(px)
                and math.isfinite(py)
                and math.isfinite(z)
                and p.bed_z[0] - 1e-9 <= z <= p.bed_z[1] + 1e-9
                and bool(np.isfinite(pts).all())
                and p.bed_x[0] - 1e-9 <= float(xs.min())
                and float(xs.max()) <= p.bed_x[1] + 1e-9
                and p.bed_y[0] - 1e-9 <= float(ys.min())
                and float(ys.max()) <= p.bed_y[1] + 1e-9
            )
            if not ok:
                for x, y in pts.tolist():
                    self.move(code, x=x, y=y, feed=feed)
                return
            wx, wy = np.abs(dx) > 5e-4, np.abs(dy) > 5e-4
            dropped = np.flatnonzero(~(wx | wy))
            run = int(dropped[0]) if dropped.size else len(pts)
            if run:
                self._run(code, xs[:run], ys[:run], dx[:run], dy[:run], wx, wy, feed)
            pts = pts[run + 1 :]

    def _run(self, code, xs, ys, dx, dy, wx, wy, feed) -> None:
        """Moves to ``(xs, ys)``, each changing X or Y (``wx``, ``wy``), from a known position."""
        step = np.sqrt(dx * dx + dy * dy + 0.0) / feed * 60.0  # + dz * dz, z stays
        self.time_s = float(np.cumsum(np.concatenate([[self.time_s], step]))[-1])
        both = (wx[: len(xs)] & wy[: len(xs)]).tolist()
        only_x = wx[: len(xs)].tolist()
        xl, yl = xs.tolist(), ys.tolist()
        if np.signbit(xs).any() or np.signbit(ys).any():  # -0.000 is written 0.000
            xw, yw = [_f(v) for v in xl], [_f(v) for v in yl]
        else:
            xw, yw = [f"{v:.3f}" for v in xl], [f"{v:.3f}" for v in yl]
        lines = [
            f"{code} X{x} Y{y}" if b else f"{code} X{x}" if a else f"{code} Y{y}"
            for x, y, a, b in zip(xw, yw, only_x, both, strict=True)
        ]
        if feed != self.feed:
            lines[0] = f"{lines[0]} F{feed:g}"
            self.feed = feed
        self.lines.extend(lines)
        self.pos = [xl[-1], yl[-1], self.pos[2]]
        lo, hi = self.lo, self.hi
        lo[0], hi[0] = min(lo[0], float(xs.min())), max(hi[0], float(xs.max()))
        lo[1], hi[1] = min(lo[1], float(ys.min())), max(hi[1], float(ys.max()))

    def valve(self, opened: bool, tool: Tool) -> None:
        p = self.profile
        key = (tool.number, opened)
        if key not in self._valves:  # filled once per tool: thousands of paths use them
            self._valves[key] = p.valve_commands(tool, opened=opened)
        self.raw(*self._valves[key])
        self.dwell(p.open_lead_s if opened else p.close_lag_s)


class _Batch:
    """The ``G1`` moves of many polylines, worked out together, each from its first point.

    What ``moves_xy`` would write for ``points[1:]`` of each polyline when the head stands on
    ``points[0]``: the words (one list comprehension for them all), the time of each move
    and the bounds, in arrays over every polyline of a layer at once. A polyline with a
    move that would be dropped (within 0.5 um of the last), a point off the bed or not
    finite is left to ``moves_xy``, and so is one the head does not stand at the start of.
    """

    def __init__(self, code: str, polylines, *, feed: float, profile: PrinterProfile, like=None):
        """``like``: a batch of the same code and profile over the same point arrays (the
        cross-linker's passes along the strands): its words and bounds are taken, and only
        the times are worked out again, at this feed (the same floats as from scratch)."""
        if (
            like is not None
            and like.code == code
            and like.profile is profile
            and len(like.polylines) == len(polylines)
            and all(a is b for a, b in zip(like.polylines, polylines, strict=True))
        ):
            self.__dict__.update(like.__dict__)
            self.feed, self.polylines = feed, polylines
            self.step = (self.dist / feed * 60.0).tolist() if self.dist is not None else []
            return
        self.code, self.feed, self.polylines, self.profile = code, feed, polylines, profile
        self.dist = None
        n = len(polylines)
        self.count = np.array([max(len(pl) - 1, 0) for pl in polylines], dtype=np.intp)
        self.offset = np.concatenate([[0], np.cumsum(self.count)])
        self.start = [(float(pl[0][0]), float(pl[0][1])) if len(pl) else None for pl in polylines]
        self.ok = np.zeros(n, dtype=bool)
        total = int(self.offset[-1])
        if total == 0:
            self.lines, self.step = [], []
            return
        pts = np.concatenate([np.asarray(pl, dtype=np.float64)[1:] for pl in polylines if len(pl)])
        firsts = np.array([s for s in self.start if s is not None], dtype=np.float64)
        run = np.repeat(np.arange(n), self.count)
        prev = np.empty_like(pts)
        prev[1:] = pts[:-1]
        heads = self.offset[:-1][self.count > 0]
        prev[heads] = firsts[self.count[[s is not None for s in self.start]] > 0]
        dx, dy = pts[:, 0] - prev[:, 0], pts[:, 1] - prev[:, 1]
        wx, wy = np.abs(dx) > 5e-4, np.abs(dy) > 5e-4
        (x0, x1), (y0, y1) = profile.bed_x, profile.bed_y
        good = (
            (wx | wy)
            & np.isfinite(pts).all(axis=1)
            & (pts[:, 0] >= x0 - 1e-9)
            & (pts[:, 0] <= x1 + 1e-9)
            & (pts[:, 1] >= y0 - 1e-9)
            & (pts[:, 1] <= y1 + 1e-9)
        )
        bad = np.bincount(run[~good], minlength=n) > 0
        self.ok = (~bad) & (self.count > 0)
        self.dist = np.sqrt(dx * dx + dy * dy + 0.0)  # dz = 0
        self.step = (self.dist / feed * 60.0).tolist()
        safe = np.where(np.isfinite(pts), pts, 0.0)
        heads_all = self.offset[:-1][self.ok]
        self.lo = np.full((n, 2), np.inf)
        self.hi = np.full((n, 2), -np.inf)
        if heads_all.size:
            self.lo[self.ok] = np.minimum.reduceat(safe, heads_all, axis=0)
            self.hi[self.ok] = np.maximum.reduceat(safe, heads_all, axis=0)
        # reduceat runs to the next head, past a skipped polyline: recompute those few
        for i in np.flatnonzero(self.ok).tolist():
            a, b = self.offset[i], self.offset[i + 1]
            nxt = np.searchsorted(heads_all, a, side="right")
            if nxt < heads_all.size and heads_all[nxt] != b:
                self.lo[i] = safe[a:b].min(axis=0)
                self.hi[i] = safe[a:b].max(axis=0)
        self.lo, self.hi = self.lo.tolist(), self.hi.tolist()
        self.end = pts[np.maximum(self.offset[1:] - 1, 0)].tolist()
        xl, yl = safe[:, 0].tolist(), safe[:, 1].tolist()
        if np.signbit(safe).any():  # -0.000 is written 0.000
            xw, yw = [_f(v) for v in xl], [_f(v) for v in yl]
        else:
            xw, yw = [f"{v:.3f}" for v in xl], [f"{v:.3f}" for v in yl]
        self.lines = [
            f"{code} X{x} Y{y}" if b else f"{code} X{x}" if a else f"{code} Y{y}"
            for x, y, a, b in zip(xw, yw, wx.tolist(), (wx & wy).tolist(), strict=True)
        ]

    def emit(self, em: _Emitter, i: int) -> None:
        """``em.moves_xy(code, polylines[i][1:], feed=feed)``."""
        z = em.pos[2]
        p = em.profile
        if not (
            self.ok[i]
            and em.pos[0] == self.start[i][0]
            and em.pos[1] == self.start[i][1]
            and math.isfinite(z)
            and p.bed_z[0] - 1e-9 <= z <= p.bed_z[1] + 1e-9
        ):
            pl = self.polylines[i]
            if len(pl) > 1:
                em.moves_xy(self.code, np.asarray(pl, dtype=np.float64)[1:], feed=self.feed)
            return
        a, b = int(self.offset[i]), int(self.offset[i + 1])
        lines = self.lines[a:b]
        if self.feed != em.feed:
            lines[0] = f"{lines[0]} F{self.feed:g}"
            em.feed = self.feed
        em.lines.extend(lines)
        t = em.time_s
        for v in self.step[a:b]:
            t += v
        em.time_s = t
        em.pos = [self.end[i][0], self.end[i][1], z]
        lo, hi = em.lo, em.hi
        lo[0], hi[0] = min(lo[0], self.lo[i][0]), max(hi[0], self.hi[i][0])
        lo[1], hi[1] = min(lo[1], self.lo[i][1]), max(hi[1], self.hi[i][1])


def tool_valves(profile: PrinterProfile) -> str:
    """Each tool's valve commands in one header line: ``T0 <open> / <close>; T1 ...``."""
    return "; ".join(
        f"{t.select} {' | '.join(profile.valve_commands(t, opened=True))} / "
        f"{' | '.join(profile.valve_commands(t, opened=False))}"
        for t in profile.tools
    )


def _tool_on(em: _Emitter, tool: Tool, *, on: bool) -> None:
    p = em.profile
    if on:
        em.raw(tool.select)
        if tool.pressure_set:
            em.raw(p.fill(tool.pressure_set, tool=tool.number, kpa=tool.pressure_kpa))
    elif tool.pressure_off:
        em.raw(p.fill(tool.pressure_off, tool=tool.number))


def crosslink_passes(layer, tool: Tool) -> list[np.ndarray]:
    """The cross-linker's passes over ``layer``: ``(N, 2)`` point arrays [mm].

    ``tool.coverage == 'strands'``: the layer's deposition paths themselves. ``'raster'``:
    lines along X, ``tool.spray_width_mm`` apart, over the layer's outline widened by half that
    width (so every point of the outline is within half a width of a pass), in alternating
    directions.
    """
    if tool.coverage == "strands":
        return [np.asarray(path.points, dtype=float) for path in layer.paths]
    from shapely.geometry import LineString

    w = tool.spray_width_mm
    area = layer.outline.buffer(w / 2.0)
    if area.is_empty:
        return []
    xmin, ymin, xmax, ymax = area.bounds
    out = []
    for k, y in enumerate(np.arange(ymin + w / 2.0, ymax, w)):
        cut = area.intersection(LineString([(xmin - 1.0, y), (xmax + 1.0, y)]))
        pieces = [
            np.asarray(piece.coords)[:, :2]
            for piece in getattr(cut, "geoms", [cut])
            if piece.geom_type == "LineString" and piece.length > 0
        ]
        pieces = [piece[np.argsort(piece[:, 0])] for piece in pieces]
        pieces.sort(key=lambda piece: piece[0, 0])
        if k % 2:  # serpentine: every other line right to left
            pieces = [piece[::-1] for piece in reversed(pieces)]
        out += pieces
    return out


def _crosslink(em: _Emitter, layer, z: float, like: _Batch | None = None) -> None:
    """The cross-linker over what ``layer`` printed, at height ``z``, then its dwell.

    ``like``: the layer's deposition batch, whose words the passes along the strands reuse.
    """
    p = em.profile
    xl = p.crosslinker
    feed = xl.feed or p.print_feed
    em.raw(f"; cross-linker {xl.select} over layer {layer.index} ({xl.coverage})")
    em.move("G0", z=z, feed=p.z_feed)
    _tool_on(em, xl, on=True)
    passes = crosslink_passes(layer, xl)
    batch = _Batch("G1", passes, feed=feed, profile=p, like=like)
    for i, points in enumerate(passes):
        em.move("G0", x=points[0][0], y=points[0][1], feed=p.travel_feed)
        em.valve(True, xl)
        batch.emit(em, i)
        em.valve(False, xl)
    _tool_on(em, xl, on=False)
    em.dwell(xl.dwell_s)


def to_gcode(
    toolpath: Toolpath,
    profile: PrinterProfile,
    *,
    metadata: dict | None = None,
    generator: str | None = None,
) -> str:
    """G-code text for a toolpath on a printer.

    Parameters
    ----------
    toolpath : Toolpath
        Coordinates already in the machine frame (mm).
    profile : PrinterProfile
    metadata : dict, optional
        Extra ``; key: value`` header lines (design parameters, porosity statistics), in order.
    generator : str, optional
        Generator line; default ``warp-scaffold <version>``.

    Returns
    -------
    str
        The program, ``\\n`` line ends, ending with a newline.

    Raises
    ------
    ValueError
        A move outside the bed, or a toolpath that deposits nothing.
    """
    from scaffold import __version__

    if toolpath.path_count == 0:
        raise ValueError("the toolpath deposits nothing (every layer is empty)")
    p = profile
    em = _Emitter(profile=p)
    ink = p.bioink
    xl = p.crosslinker
    em.raw(*p.start_code)
    em.lines.append("; bio-ink")
    _tool_on(em, ink, on=True)
    if any(c.split(";")[0].strip().upper().split()[:1] == ["G28"] for c in p.start_code):
        # homed: at the bed's minimum corner
        em.pos = [float(p.bed_x[0]), float(p.bed_y[0]), float(p.bed_z[0])]
    th = p.travel_height
    for layer in toolpath.layers:
        z = layer.z_mm
        em.lines.append(
            f"; layer {layer.index} z {_f(z)} walk {layer.walk_deg:g} deg, "
            f"{len(layer.offsets_mm)} strands, {len(layer.paths)} paths"
        )
        batch = _Batch("G1", [path.points for path in layer.paths], feed=p.print_feed, profile=p)
        for i, path in enumerate(layer.paths):
            x0, y0 = path.points[0]
            em.move("G0", z=z + th, feed=p.z_feed)
            em.move("G0", x=x0, y=y0, feed=p.travel_feed)
            em.move("G1", z=z, feed=p.z_feed)
            em.valve(True, ink)
            batch.emit(em, i)
            em.valve(False, ink)
            em.move("G0", z=z + th, feed=p.z_feed)
        if xl.mode == "per-layer" and layer.paths:
            _crosslink(em, layer, z + th, like=batch)
            _tool_on(em, ink, on=True)
    _tool_on(em, ink, on=False)
    if xl.mode == "end":
        top = next(layer for layer in reversed(toolpath.layers) if layer.paths)
        _crosslink(em, top, toolpath.layers[-1].z_mm + th)
    em.lines.append("; end: valve closed, pressure off")
    for t in p.tools:
        em.raw(*p.valve_commands(t, opened=False))
    em.raw(*p.end_code)
    body = em.lines

    d = toolpath.diameter_mm
    lo, hi = em.lo, em.hi
    header = {
        "generator": generator or f"warp-scaffold {__version__}",
        "profile": p.name,
        "firmware": p.firmware,
        "units": "mm, mm/min, s",
        "nozzle_mm": f"{d:g}",
        "layer_height_mm": f"{toolpath.layer_height_mm:g}",
        "theta_deg": f"{toolpath.theta_deg:g}",
        "layers": str(len(toolpath.layers)),
        "paths": str(toolpath.path_count),
        "deposited_length_mm": f"{toolpath.deposited_length_mm:.1f}",
        "material_volume_mm3": f"{toolpath.material_volume_mm3:.3f}",
        "estimated_time_s": f"{em.time_s:.1f}",
        "bounds_mm": (
            f"X {_f(lo[0])} {_f(hi[0])} Y {_f(lo[1])} {_f(hi[1])} Z {_f(lo[2])} {_f(hi[2])}"
        ),
        "valve_open": " | ".join(p.valve_open),
        "valve_close": " | ".join(p.valve_close),
        "valves": tool_valves(p),
        "crosslinker": f"{xl.select} {xl.mode}, dwell {xl.dwell_s:g} s",
        "crosslinker_coverage": (
            f"{xl.coverage}, spray width {xl.spray_width_mm:g} mm, feed "
            f"{xl.feed or p.print_feed:g} mm/min"
        ),
    }
    for k, v in (metadata or {}).items():
        header[str(k)] = str(v)
    head = [f"; {k}: {str(v).replace(chr(10), ' ')}" for k, v in header.items()]
    return "\n".join([*head, HEADER_END, *body]) + "\n"


def read_header(text: str) -> dict[str, str]:
    """The ``; key: value`` header of a program written by :func:`to_gcode`."""
    out = {}
    for line in text.splitlines():
        if line.strip() == HEADER_END:
            break
        if line.startswith("; ") and ": " in line:
            k, v = line[2:].split(": ", 1)
            out[k.strip()] = v.strip()
    return out
