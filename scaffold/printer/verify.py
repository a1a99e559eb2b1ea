"""Re-simulate a bioprinting G-code program and check it against the printer and the plan.

An interpreter of the subset :mod:`scaffold.printer.gcode` emits (``G0``/``G1`` with X Y Z F,
``G4``, ``G21``, ``G28``, ``G90``/``G91``, ``M400``, tool selects, the profile's valve and pressure
commands; other ``M`` commands and the profile's own start/end lines pass without effect,
anything else is refused) follows the head, the valve and the pressure line by line.
:func:`verify_gcode` reports

* **bounds**: every position inside the profile's bed;
* **cross-linker**: each layer's printed strands (the top layer's, for a profile dispensing it
  at the end) within half the cross-linker's spray width of one of its passes;
* **valve**: per tool (each tool's own valve and pressure commands, from the profile): a valve
  open only on ``G1`` moves (never on a ``G0`` travel) and only while its tool is the active
  one, every valve change behind an ``M400`` fence, and the program ending with every valve
  closed and every pressure off;
* with a plan (the hierarchical JSON toolpath): **strands outside the contour** (deposited
  material, the strand centre line widened by half the diameter, beyond the layer's outline),
  the **minimum gap** between neighbouring parallel strands (below the strand diameter they
  overlap), and the **achieved porosity per region** (eq. 4 on the strand spacings read back from
  the G-code) against the plan's target.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from scaffold.printer.profiles import PrinterProfile

CONTOUR_TOLERANCE_MM = 0.01
"""Material may stand this far beyond the outline before it counts as outside."""

POROSITY_TOLERANCE = 0.05
"""Largest accepted |achieved - target| porosity of a region."""

STRAND_ANGLE_TOLERANCE_DEG = 2.0
GCODE_RESOLUTION_MM = 0.0015
"""Coordinates are written to 0.001 mm: two strands at exactly D may read back this close."""
MAX_LISTED = 5
"""Findings of one kind listed in full; the rest are counted."""

_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")


@dataclass(frozen=True, kw_only=True)
class Deposit:
    """A ``G1`` move with the bio-ink valve open: ``(x, y)`` from ``p0`` to ``p1`` at ``z``."""

    line: int
    z: float
    p0: tuple[float, float]
    p1: tuple[float, float]


@dataclass(kw_only=True)
class Simulation:
    """What the interpreter saw (positions in mm, time in s)."""

    moves: int = 0
    travel_moves: int = 0
    deposits: list[Deposit] = field(default_factory=list)
    crosslinker_moves: int = 0
    crosslinks: list[Deposit] = field(default_factory=list)
    """Cross-linker ``G1`` passes (valve open), ``z`` being the bio-ink layer they follow."""
    lo: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    hi: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    time_s: float = 0.0
    valve_changes: int = 0
    errors: list[tuple[str, int, str]] = field(default_factory=list)
    end_valve_open: bool = False
    end_pressure_on: list[int] = field(default_factory=list)
    header: dict = field(default_factory=dict)

    def error(self, kind: str, line: int, message: str) -> None:
        self.errors.append((kind, line, message))


def simulate(text: str, profile: PrinterProfile) -> Simulation:
    """Interpret a G-code program for ``profile``; problems are recorded, not raised.

    Parameters
    ----------
    text : str
        The program.
    profile : PrinterProfile

    Returns
    -------
    Simulation
    """
    from scaffold.printer.gcode import read_header

    sim = Simulation(header=read_header(text))
    fenced = {
        t.number: any(c.strip().upper() == "M400" for c in t.valve_open) for t in profile.tools
    }

    def sharing(command: str, opened: bool) -> list[int]:
        """The tools whose valve ``command`` opens (closes): two where they share one valve."""
        upper = command.strip().upper()
        return [
            t.number
            for t in profile.tools
            if upper in (c.strip().upper() for c in profile.valve_commands(t, opened=opened))
        ]

    ink = profile.bioink.number
    profile_lines = {
        c.split(";")[0].strip().upper()
        for c in (*profile.start_code, *profile.end_code, *profile.safe_commands)
    }
    pos = np.full(3, np.nan)
    absolute = True
    feed = math.nan
    tool = 0
    valves: dict[int, bool] = {}  # tool (the first of those sharing a valve) -> open
    layer_z = math.nan  # the last bio-ink layer deposited
    pressure: dict[int, bool] = {}
    last_cmd = ""
    limits = (profile.bed_x, profile.bed_y, profile.bed_z)
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.split(";", 1)[0].strip()
        if not line:
            continue
        upper = line.upper()
        head = upper.split()[0]
        what = profile.classify(line)
        if what is not None and what[0] in ("open", "close"):
            opening = what[0] == "open"
            owners = sharing(line, opening)
            key = owners[0]
            if opening and len(owners) == 1 and key != tool:
                sim.error(
                    "valve",
                    no,
                    f"T{key}'s valve opened while T{tool} is the active tool (a tool's valve "
                    "may only be open while that tool is active)",
                )
            if opening != valves.get(key, False):
                sim.valve_changes += 1
                if fenced.get(key, False) and last_cmd != "M400":
                    sim.error(
                        "fence",
                        no,
                        f"valve {'opened' if opening else 'closed'} without "
                        "an M400 fence before it (moves still queued would run with the "
                        "wrong valve state)",
                    )
            valves[key] = opening
            last_cmd = upper
            continue
        if what is not None:  # a pressure command
            pressure[what[1]] = (what[2] or 0.0) > 0
            last_cmd = upper
            continue
        valve_open = any(valves.values())
        words = dict((k.upper(), float(v)) for k, v in _WORD.findall(line))
        if head in ("G0", "G1", "G00", "G01"):
            target = pos.copy()
            for i, axis in enumerate("XYZ"):
                if axis in words:
                    v = words[axis]
                    target[i] = v if absolute else (0.0 if np.isnan(pos[i]) else pos[i]) + v
            if "F" in words:
                feed = words["F"]
                if feed <= 0:
                    sim.error("feed", no, f"feed rate F{feed:g} must be positive")
            for i, axis in enumerate("XYZ"):
                t = target[i]
                if not math.isnan(t) and not (limits[i][0] - 1e-6 <= t <= limits[i][1] + 1e-6):
                    sim.error(
                        "bounds",
                        no,
                        f"{axis}{t:.3f} is outside the bed of {profile.name} "
                        f"({axis} {limits[i][0]:g}..{limits[i][1]:g} mm)",
                    )
            travel = head in ("G0", "G00")
            sim.moves += 1
            if travel:
                sim.travel_moves += 1
                if valve_open:
                    sim.error(
                        "valve",
                        no,
                        "valve open during a G0 travel (material deposited along the travel)",
                    )
            if valve_open and not travel and not np.isnan(pos).any():
                if tool == ink:
                    if abs(target[2] - pos[2]) > 1e-6:
                        sim.error(
                            "valve",
                            no,
                            "valve open on a Z move (deposition must be in the layer plane)",
                        )
                    elif np.hypot(*(target[:2] - pos[:2])) > 1e-9:
                        layer_z = float(pos[2])
                        sim.deposits.append(
                            Deposit(
                                line=no,
                                z=float(pos[2]),
                                p0=(float(pos[0]), float(pos[1])),
                                p1=(float(target[0]), float(target[1])),
                            )
                        )
                else:
                    sim.crosslinker_moves += 1
                    if np.hypot(*(target[:2] - pos[:2])) > 1e-9:
                        sim.crosslinks.append(
                            Deposit(
                                line=no,
                                z=float(layer_z),
                                p0=(float(pos[0]), float(pos[1])),
                                p1=(float(target[0]), float(target[1])),
                            )
                        )
            if not np.isnan(pos).any() and not np.isnan(target).any() and feed > 0:
                sim.time_s += float(np.linalg.norm(target - pos)) / feed * 60.0
            pos = target
            known = ~np.isnan(pos)
            sim.lo[known] = np.minimum(sim.lo[known], pos[known])
            sim.hi[known] = np.maximum(sim.hi[known], pos[known])
        elif head == "G4":
            sim.time_s += words.get("P", 0.0) / 1000.0 + words.get("S", 0.0)
        elif head == "G28":
            axes = [i for i, a in enumerate("XYZ") if a in upper[3:]] or [0, 1, 2]
            for i in axes:
                pos[i] = limits[i][0]
        elif head == "G90":
            absolute = True
        elif head == "G91":
            absolute = False
        elif head == "G21":
            pass
        elif re.fullmatch(r"T\d+", head):
            if valve_open:
                sim.error("valve", no, f"tool change to {head} with the valve open")
            tool = int(head[1:])
        elif head.startswith("M") or upper in profile_lines:
            pass  # M400, machine M codes and the profile's own start/end lines: no motion
        else:
            sim.error(
                "unsupported",
                no,
                f"unsupported command {line!r} (this checker reads "
                "G0 G1 G4 G21 G28 G90 G91, M codes and tool selects)",
            )
        last_cmd = upper
    open_at_end = sorted(t for t, is_open in valves.items() if is_open)
    sim.end_valve_open = bool(open_at_end)
    sim.end_pressure_on = sorted(t for t, on in pressure.items() if on)
    if open_at_end:
        sim.error(
            "valve",
            0,
            f"the program ends with the valve of {', '.join(f'T{t}' for t in open_at_end)} open",
        )
    if sim.end_pressure_on:
        sim.error(
            "pressure",
            0,
            "the program ends with pressure on for tool(s) "
            f"{', '.join(f'T{t}' for t in sim.end_pressure_on)}",
        )
    return sim


def _strands(deposits: list[Deposit], min_length: float):
    """Long deposition segments: angle mod 180 [deg], end points, G-code lines."""
    if not deposits:
        return np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=int)
    p0 = np.array([d.p0 for d in deposits])
    p1 = np.array([d.p1 for d in deposits])
    v = p1 - p0
    keep = np.hypot(v[:, 0], v[:, 1]) >= min_length
    ang = np.degrees(np.arctan2(v[keep, 1], v[keep, 0])) % 180.0
    lines = np.array([d.line for d in deposits])[keep]
    return ang, p0[keep], p1[keep], lines


def min_strand_gap(deposits: list[Deposit], *, diameter: float) -> tuple[float, int | None]:
    """Smallest centre distance between parallel neighbouring strands of a layer.

    Strands are deposition segments at least ``2 D`` long; two count as neighbours when they run
    within ``STRAND_ANGLE_TOLERANCE_DEG`` of each other and overlap by more than ``D`` along
    their length.

    Returns
    -------
    gap : float [mm]
        ``inf`` when no two strands are neighbours.
    line : int or None
        A G-code line of the closest pair.
    """
    ang, p0, p1, lines = _strands(deposits, 2 * diameter)
    best, where = math.inf, None
    if ang.size < 2:
        return best, where
    for a0 in np.unique(np.round(ang) % 180.0):
        diff = np.abs((ang - a0 + 90.0) % 180.0 - 90.0)
        sel = np.flatnonzero(diff <= STRAND_ANGLE_TOLERANCE_DEG)
        if sel.size < 2:
            continue
        two = np.radians(2.0 * ang[sel])  # mean direction of axial angles (wrap at 180)
        a = 0.5 * math.atan2(float(np.sin(two).mean()), float(np.cos(two).mean()))
        d = np.array([math.cos(a), math.sin(a)])
        n = np.array([-d[1], d[0]])
        v = 0.5 * (p0[sel] + p1[sel]) @ n
        ua, ub = p0[sel] @ d, p1[sel] @ d
        u0, u1 = np.minimum(ua, ub), np.maximum(ua, ub)
        order = np.argsort(v)
        v, u0, u1, idx = v[order], u0[order], u1[order], sel[order]
        for i in range(len(v)):
            for j in range(i + 1, len(v)):
                gap = v[j] - v[i]
                if gap >= best:
                    break
                overlap = min(u1[i], u1[j]) - max(u0[i], u0[j])
                if overlap > diameter:
                    best, where = float(gap), int(lines[idx[j]])
                    break
    return best, where


def uncovered_strands(
    deposits: list[Deposit], passes: list[Deposit], *, width: float
) -> list[Deposit]:
    """The deposits (of one layer) not wholly within ``width / 2`` [mm] (in the plane) of the
    cross-linker's passes."""
    import shapely

    if not deposits:
        return []
    if not passes:
        return list(deposits)
    wet = shapely.buffer(
        shapely.multilinestrings([[d.p0, d.p1] for d in passes]),
        width / 2.0 + GCODE_RESOLUTION_MM,
        quad_segs=4,
    )
    shapely.prepare(wet)
    printed = shapely.linestrings([[d.p0, d.p1] for d in deposits])
    return [d for d, ok in zip(deposits, shapely.covers(wet, printed), strict=True) if not ok]


def _layers(deposits: list[Deposit]) -> dict[float, list[Deposit]]:
    out: dict[float, list[Deposit]] = {}
    for d in deposits:
        out.setdefault(round(d.z, 4), []).append(d)
    return out


def strand_offsets(
    deposits: list[Deposit], *, walk_deg: float, diameter: float, planned=None
) -> np.ndarray:
    """Distinct positions, along the walk direction, of a layer's strands (sorted, mm).

    Deposits at least ``D`` long running across the walk direction count; with ``planned``
    offsets, only those on a planned strand line (within 1 um; boundary links that happen to
    run along the strands are not infill strands).
    """
    a = math.radians(walk_deg)
    n = np.array([math.cos(a), math.sin(a)])
    ang, p0, p1, _ = _strands(deposits, diameter)
    strand_deg = (walk_deg + 90.0) % 180.0
    keep = np.abs((ang - strand_deg + 90.0) % 180.0 - 90.0) <= STRAND_ANGLE_TOLERANCE_DEG
    v = np.sort(0.5 * (p0[keep] + p1[keep]) @ n)
    if v.size == 0:
        return v
    groups = np.split(v, np.flatnonzero(np.diff(v) > diameter / 4) + 1)
    out = np.array([g.mean() for g in groups])
    if planned is not None and len(planned):
        planned = np.sort(np.asarray(planned, dtype=np.float64))
        j = np.clip(np.searchsorted(planned, out), 1, len(planned) - 1)
        near = np.minimum(np.abs(planned[j] - out), np.abs(planned[j - 1] - out))
        out = out[near <= 1e-3]
    return out


def verify_gcode(
    text: str,
    profile: PrinterProfile,
    *,
    plan: dict | None = None,
    diameter: float | None = None,
    contour_tolerance: float = CONTOUR_TOLERANCE_MM,
    porosity_tolerance: float = POROSITY_TOLERANCE,
) -> dict:
    """Check a G-code program; returns a JSON-ready report with ``ok`` and ``errors``.

    Parameters
    ----------
    text : str
        The program.
    profile : PrinterProfile
    plan : dict, optional
        The hierarchical JSON toolpath (:func:`scaffold.io.toolpath.toolpath_document`):
        outlines, walk directions and region targets per layer. Without it the contour and
        porosity checks are skipped (and say so).
    diameter : float [mm], optional
        Strand diameter; default the plan's, else the header's ``nozzle_mm``.
    contour_tolerance : float [mm]
    porosity_tolerance : float

    Returns
    -------
    dict
        ``ok``, ``errors`` (``{kind, line, message}``), ``bounds_mm``, ``moves``,
        ``deposition_moves``, ``valve_changes``, ``min_strand_gap_mm``, ``strands_outside``,
        ``regions`` (achieved vs target porosity), ``estimated_time_s``, ``checks``.
    """
    import shapely

    from scaffold.printer.spacing import cell_porosity
    from scaffold.printer.toolpath import local_spacing, outline_from_rings, region_samples

    sim = simulate(text, profile)
    if diameter is None:
        if plan is not None:
            diameter = float(plan["diameter_mm"])
        elif "nozzle_mm" in sim.header:
            diameter = float(sim.header["nozzle_mm"])
    checks = {"bounds": "checked", "valve": "checked"}
    by_z = _layers(sim.deposits)
    gap, gap_line = math.inf, None
    if diameter is not None:
        for deps in by_z.values():
            g, ln = min_strand_gap(deps, diameter=diameter)
            if g < gap:
                gap, gap_line = g, ln
        checks["strand_gap"] = "checked"
        if gap < diameter - GCODE_RESOLUTION_MM:
            sim.error(
                "overlap",
                gap_line or 0,
                f"strands {gap:.3f} mm apart (centre to centre) overlap: the strand diameter "
                f"is {diameter:g} mm",
            )
    else:
        checks["strand_gap"] = "skipped: no diameter (no plan and no nozzle_mm header)"
    xl = profile.crosslinker
    if xl.mode == "none":
        checks["crosslink"] = "skipped: the profile dispenses no cross-linker"
    elif by_z:
        checks["crosslink"] = "checked"
        passes = _layers(sim.crosslinks)
        for z in sorted(by_z) if xl.mode == "per-layer" else sorted(by_z)[-1:]:
            bad = uncovered_strands(by_z[z], passes.get(z, []), width=xl.spray_width_mm)
            if bad:
                sim.error(
                    "crosslink",
                    bad[0].line,
                    f"layer at Z{z:.3f}: {len(bad)} of its {len(by_z[z])} deposition moves are "
                    f"not covered by the cross-linker ({xl.select}: no pass within "
                    f"{xl.spray_width_mm / 2:g} mm of them)",
                )
    outside = 0
    regions_out = []
    if plan is not None:
        checks["contour"] = "checked"
        checks["porosity"] = "checked"
        layers = {round(float(layer["z_mm"]), 4): layer for layer in plan["layers"]}
        for z, deps in by_z.items():
            layer = layers.get(z)
            if layer is None:
                sim.error(
                    "contour",
                    deps[0].line,
                    f"deposition at Z{z:.3f}, a height the plan has no layer at",
                )
                continue
            outline = outline_from_rings(layer["outline"])
            allowed = outline.buffer(contour_tolerance)
            segs = shapely.linestrings([[d.p0, d.p1] for d in deps])
            material = shapely.buffer(segs, diameter / 2.0, quad_segs=4)
            stray = shapely.area(shapely.difference(material, allowed))
            bad = np.flatnonzero(stray > max(contour_tolerance, 1e-3) * diameter)
            outside += len(bad)
            for i in bad[:MAX_LISTED]:
                sim.error(
                    "contour",
                    deps[i].line,
                    f"strand deposited outside the layer's contour ({stray[i]:.4f} mm^2 of "
                    f"material beyond it)",
                )
            if len(bad) > MAX_LISTED:
                sim.error("contour", 0, f"... and {len(bad) - MAX_LISTED} more strands outside")
        for reg in plan.get("regions", []):
            la, lb = reg["layers"]
            za = round(float(plan["layers"][la]["z_mm"]), 4)
            zb = round(float(plan["layers"][lb]["z_mm"]), 4)
            wa, wb = (float(plan["layers"][i]["walk_deg"]) for i in (la, lb))
            outline = outline_from_rings(plan["layers"][la]["outline"]).intersection(
                outline_from_rings(plan["layers"][lb]["outline"])
            )
            pts = region_samples(outline.buffer(-diameter / 2.0), reg["bounds"], diameter)
            oa = strand_offsets(
                by_z.get(za, []),
                walk_deg=wa,
                diameter=diameter,
                planned=plan["layers"][la].get("offsets_mm"),
            )
            ob = strand_offsets(
                by_z.get(zb, []),
                walk_deg=wb,
                diameter=diameter,
                planned=plan["layers"][lb].get("offsets_mm"),
            )
            na = np.array([math.cos(math.radians(wa)), math.sin(math.radians(wa))])
            nb = np.array([math.cos(math.radians(wb)), math.sin(math.radians(wb))])
            sa, sb = local_spacing(oa, pts @ na), local_spacing(ob, pts @ nb)
            ok = np.isfinite(sa) & np.isfinite(sb) & (sa >= diameter) & (sb >= diameter)
            achieved = (
                float(
                    np.mean(
                        cell_porosity(
                            sa[ok], sb[ok], diameter=diameter, theta=float(plan["theta_deg"])
                        )
                    )
                )
                if ok.any()
                else math.nan
            )
            target = float(reg["target_porosity"])
            entry = {
                "layers": [la, lb],
                "bounds": reg["bounds"],
                "target_porosity": target,
                "achieved_porosity": achieved,
            }
            regions_out.append(entry)
            if not math.isfinite(achieved):
                sim.error(
                    "porosity",
                    0,
                    f"region {reg['bounds']} of layers {la}/{lb}: no "
                    "strands found in the G-code where the plan has them",
                )
            elif abs(achieved - target) > porosity_tolerance:
                sim.error(
                    "porosity",
                    0,
                    f"region {[round(b, 2) for b in reg['bounds']]} of layers {la}/{lb}: "
                    f"porosity {achieved:.3f}, target {target:.3f} (tolerance "
                    f"{porosity_tolerance:g})",
                )
    else:
        checks["contour"] = "skipped: no plan (--plan FILE.json)"
        checks["porosity"] = "skipped: no plan (--plan FILE.json)"
    errors = [{"kind": k, "line": ln, "message": m} for k, ln, m in sim.errors]
    finite = np.isfinite(sim.lo) & np.isfinite(sim.hi)
    return {
        "ok": not errors,
        "errors": errors,
        "profile": profile.name,
        "bounds_mm": {
            a: [float(sim.lo[i]), float(sim.hi[i])] if finite[i] else None
            for i, a in enumerate("xyz")
        },
        "moves": sim.moves,
        "travel_moves": sim.travel_moves,
        "deposition_moves": len(sim.deposits),
        "crosslinker_moves": sim.crosslinker_moves,
        "valve_changes": sim.valve_changes,
        "layers": len(by_z),
        "min_strand_gap_mm": gap if math.isfinite(gap) else None,
        "strands_outside": outside,
        "regions": regions_out,
        "estimated_time_s": sim.time_s,
        "ends_valve_closed": not sim.end_valve_open,
        "ends_pressure_off": not sim.end_pressure_on,
        "checks": checks,
    }
