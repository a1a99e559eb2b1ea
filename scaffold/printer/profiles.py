"""Printer profiles: one TOML file per machine (built in: ``profiles/*.toml``; users add their own).

A profile says what the machine reaches, how fast to move, and which commands open and close
each tool's valve, set and release its pressure, select the bio-ink (T0) and cross-linker (T1)
tools, start and end a job, and bring the head to a safe state (every valve closed, every pressure
off) on any stop. ``[valve]`` and ``[pressure]`` give the commands every tool uses unless its own
``[tools.<name>]`` table overrides them (``valve_open``, ``valve_close``, ``pressure_set``,
``pressure_off``): a dual-head printer has one valve per tool. The safe commands must close every
tool's valve and release every tool's pressure (checked on loading).
Command templates may use ``{tool}`` (tool number), ``{kpa}`` (pressure in kPa), ``{fraction}``
(pressure as a fraction of ``full_scale_kpa``) and ``{ms}`` (a dwell in milliseconds).
"""

from __future__ import annotations

import os
import re
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

PROFILE_DIR = Path(__file__).with_name("profiles")
CROSSLINK_MODES = ("per-layer", "end", "none")
CROSSLINK_COVERAGES = ("strands", "raster")


def _template_regex(template: str) -> re.Pattern:
    """A regex for a filled-in command template (``{kpa}``, ``{fraction}``, ``{ms}`` become
    number groups, ``{tool}`` a tool-number group)."""
    pattern = re.escape(template.strip())
    for name, group in (
        ("tool", r"(?P<tool>\d+)"),
        ("kpa", r"(?P<kpa>[-+]?\d*\.?\d+)"),
        ("fraction", r"(?P<fraction>[-+]?\d*\.?\d+)"),
        ("ms", r"(?P<ms>\d+)"),
    ):
        pattern = pattern.replace(re.escape("{" + name + "}"), group)
    return re.compile(rf"^{pattern}$", re.IGNORECASE)


def builtin_profiles() -> tuple[str, ...]:
    """Names of the built-in profiles."""
    return tuple(sorted(p.stem for p in PROFILE_DIR.glob("*.toml")))


@dataclass(frozen=True, kw_only=True)
class Tool:
    """A dispensing tool.

    Attributes
    ----------
    select : str
        Tool-select command (``T0``).
    pressure_kpa : float [kPa]
    mode : {'per-layer', 'end', 'none'}
        Cross-linker only: when it is dispensed.
    dwell_s : float [s]
        Cross-linker only: dwell after dispensing.
    valve_open, valve_close : tuple of str
        This tool's valve commands, templates (``{tool}`` is its number); ``M400`` is a fence.
    pressure_set, pressure_off : str
        This tool's pressure commands, templates; empty: regulated by hand.
    feed : float or None [mm/min]
        Cross-linker only: feed rate of its passes (``None``: the profile's print feed).
    coverage : {'strands', 'raster'}
        Cross-linker only: its passes follow the layer's deposited strands, or raster the
        layer's outline at ``spray_width_mm`` spacing.
    spray_width_mm : float [mm]
        Cross-linker only: the width one pass wets (the raster spacing, and how far from a
        pass a printed strand still counts as covered).
    """

    select: str
    pressure_kpa: float
    mode: str = "none"
    dwell_s: float = 0.0
    valve_open: tuple[str, ...] = ()
    valve_close: tuple[str, ...] = ()
    pressure_set: str = ""
    pressure_off: str = ""
    feed: float | None = None
    coverage: str = "strands"
    spray_width_mm: float = 1.0

    @property
    def number(self) -> int:
        """The tool number of ``select`` (``T1`` -> 1)."""
        return int(self.select.strip().lstrip("Tt") or 0)


@dataclass(frozen=True, kw_only=True)
class PrinterProfile:
    """A printer's limits, motion and valve/pressure commands (mm, mm/min, s, kPa)."""

    name: str
    description: str
    firmware: str
    bed_x: tuple[float, float]
    bed_y: tuple[float, float]
    bed_z: tuple[float, float]
    print_feed: float
    travel_feed: float
    z_feed: float
    travel_height: float
    valve_open: tuple[str, ...]
    valve_close: tuple[str, ...]
    open_lead_s: float
    close_lag_s: float
    dwell: str
    pressure_set: str
    pressure_off: str
    full_scale_kpa: float
    bioink: Tool
    crosslinker: Tool
    start_code: tuple[str, ...]
    end_code: tuple[str, ...]
    safe_commands: tuple[str, ...]
    source: str = ""

    def fill(self, template: str, *, tool: int = 0, kpa: float = 0.0, ms: float = 0.0) -> str:
        """A command template with ``{tool}``, ``{kpa}``, ``{fraction}``, ``{ms}`` filled in."""
        fraction = kpa / self.full_scale_kpa if self.full_scale_kpa else 0.0
        return template.format(
            tool=tool, kpa=f"{kpa:g}", fraction=f"{fraction:.3f}", ms=f"{ms:.0f}"
        )

    @property
    def tools(self) -> tuple[Tool, Tool]:
        """The bio-ink and the cross-linker tool."""
        return (self.bioink, self.crosslinker)

    def tool(self, number: int) -> Tool:
        """The tool selected by ``T<number>``; ``ValueError`` for another number."""
        for t in self.tools:
            if t.number == number:
                return t
        raise ValueError(
            f"printer profile {self.name} has no tool T{number}; its tools: "
            f"{', '.join(t.select for t in self.tools)}"
        )

    def valve_commands(self, tool: Tool, *, opened: bool) -> tuple[str, ...]:
        """``tool``'s valve-open (or close) commands, filled in (the ``M400`` fence included)."""
        templates = tool.valve_open if opened else tool.valve_close
        return tuple(self.fill(c, tool=tool.number) for c in templates)

    @cached_property
    def _classifier(self) -> tuple[dict, list]:
        valves: dict[str, tuple[str, int]] = {}
        for t in self.tools:
            for opened in (True, False):
                for c in self.valve_commands(t, opened=opened):
                    if c.strip().upper() != "M400":
                        valves.setdefault(
                            c.strip().upper(), ("open" if opened else "close", t.number)
                        )
        pressures = [
            (_template_regex(template.replace("{tool}", str(t.number))), t.number)
            for t in self.tools
            for template in (t.pressure_set, t.pressure_off)
            if template
        ]
        return valves, pressures

    def classify(self, command: str) -> tuple[str, int, float | None] | None:
        """What ``command`` does to a tool: ``('open' | 'close', tool, None)`` for a valve command
        (the ``M400`` fence is not one), ``('pressure', tool, kpa)`` for a pressure command, or
        ``None``."""
        valves, pressures = self._classifier
        text = command.strip()
        hit = valves.get(text.upper())
        if hit is not None:
            return (hit[0], hit[1], None)
        for pattern, tool in pressures:
            m = pattern.match(text)
            if m:
                g = m.groupdict()
                if g.get("kpa") is not None:
                    kpa = float(g["kpa"])
                elif g.get("fraction") is not None:
                    kpa = float(g["fraction"]) * self.full_scale_kpa
                else:
                    kpa = 0.0
                return ("pressure", tool, kpa)
        return None

    def within_bed(self, x: float, y: float, z: float) -> bool:
        """Whether ``(x, y, z)`` mm is inside the machine's reachable volume."""
        return (
            self.bed_x[0] <= x <= self.bed_x[1]
            and self.bed_y[0] <= y <= self.bed_y[1]
            and self.bed_z[0] <= z <= self.bed_z[1]
        )


def _require(table: dict, key: str, where: str, source: str):
    if key not in table:
        raise ValueError(f"printer profile {source}: missing '{where}{key}'")
    return table[key]


def _pair(v, name: str, source: str) -> tuple[float, float]:
    if not (isinstance(v, list) and len(v) == 2 and float(v[0]) < float(v[1])):
        raise ValueError(
            f"printer profile {source}: bed.{name} must be [min, max] in mm, got {v!r}"
        )
    return float(v[0]), float(v[1])


def _tool(table: dict, name: str, source: str, valve: dict, pressure: dict) -> Tool:
    t = _require(table, name, "tools.", source)
    mode = t.get("mode", "none")
    if mode not in CROSSLINK_MODES:
        raise ValueError(
            f"printer profile {source}: tools.{name}.mode {mode!r}; valid: "
            f"{', '.join(CROSSLINK_MODES)}"
        )
    coverage = t.get("coverage", "strands")
    if coverage not in CROSSLINK_COVERAGES:
        raise ValueError(
            f"printer profile {source}: tools.{name}.coverage {coverage!r}; valid: "
            f"{', '.join(CROSSLINK_COVERAGES)}"
        )
    for key in ("feed", "spray_width_mm"):
        if key in t and not float(t[key]) > 0:
            raise ValueError(
                f"printer profile {source}: tools.{name}.{key} must be positive, got {t[key]}"
            )
    return Tool(
        select=str(_require(t, "select", f"tools.{name}.", source)),
        pressure_kpa=float(t.get("pressure_kpa", 0.0)),
        mode=mode,
        dwell_s=float(t.get("dwell_s", 0.0)),
        valve_open=tuple(t.get("valve_open", _require(valve, "open", "valve.", source))),
        valve_close=tuple(t.get("valve_close", _require(valve, "close", "valve.", source))),
        pressure_set=str(t.get("pressure_set", pressure.get("set", ""))),
        pressure_off=str(t.get("pressure_off", pressure.get("off", ""))),
        feed=float(t["feed"]) if "feed" in t else None,
        coverage=coverage,
        spray_width_mm=float(t.get("spray_width_mm", 1.0)),
    )


def _check_safe_state(profile: PrinterProfile) -> PrinterProfile:
    """The safe commands must close every tool's valve and release every tool's pressure."""
    safe = {c.strip().upper() for c in profile.safe_commands}
    for t in profile.tools:
        needed = [c for c in profile.valve_commands(t, opened=False) if c.strip().upper() != "M400"]
        if t.pressure_off:
            needed.append(profile.fill(t.pressure_off, tool=t.number))
        missing = [c for c in needed if c.strip().upper() not in safe]
        if missing:
            raise ValueError(
                f"printer profile {profile.source}: safe.commands must close every tool's valve "
                f"and release its pressure; missing for {t.select}: {', '.join(missing)}"
            )
    return profile


def parse_profile(data: dict, source: str = "<profile>") -> PrinterProfile:
    """Build a profile from a parsed TOML table; ``ValueError`` naming a missing or bad key."""
    bed = _require(data, "bed", "", source)
    motion = _require(data, "motion", "", source)
    valve = _require(data, "valve", "", source)
    pressure = data.get("pressure", {})
    code = data.get("code", {})
    tools = _require(data, "tools", "", source)
    feeds = {
        k: float(_require(motion, k, "motion.", source))
        for k in ("print_feed", "travel_feed", "z_feed")
    }
    for k, v in feeds.items():
        if v <= 0:
            raise ValueError(
                f"printer profile {source}: motion.{k} must be positive mm/min, got {v}"
            )
    profile = PrinterProfile(
        name=str(data.get("name", Path(source).stem)),
        description=str(data.get("description", "")),
        firmware=str(data.get("firmware", "marlin")),
        bed_x=_pair(_require(bed, "x", "bed.", source), "x", source),
        bed_y=_pair(_require(bed, "y", "bed.", source), "y", source),
        bed_z=_pair(_require(bed, "z", "bed.", source), "z", source),
        travel_height=float(motion.get("travel_height", 1.0)),
        valve_open=tuple(_require(valve, "open", "valve.", source)),
        valve_close=tuple(_require(valve, "close", "valve.", source)),
        open_lead_s=float(valve.get("open_lead_s", 0.0)),
        close_lag_s=float(valve.get("close_lag_s", 0.0)),
        dwell=str(valve.get("dwell", "G4 P{ms}")),
        pressure_set=str(pressure.get("set", "")),
        pressure_off=str(pressure.get("off", "")),
        full_scale_kpa=float(pressure.get("full_scale_kpa", 0.0)),
        bioink=_tool(tools, "bioink", source, valve, pressure),
        crosslinker=_tool(tools, "crosslinker", source, valve, pressure),
        start_code=tuple(code.get("start", ())),
        end_code=tuple(code.get("end", ())),
        safe_commands=tuple(_require(data.get("safe", {}), "commands", "safe.", source)),
        source=source,
        **feeds,
    )
    if profile.bioink.number == profile.crosslinker.number:
        raise ValueError(
            f"printer profile {source}: the bio-ink and the cross-linker are both "
            f"{profile.bioink.select}; give each tool its own number"
        )
    return _check_safe_state(profile)


def load_profile(name_or_path: str | os.PathLike) -> PrinterProfile:
    """A built-in profile by name, or a user's TOML file by path.

    Raises
    ------
    ValueError
        Unknown name (the message lists the built-in ones), unreadable TOML, or a bad key.
    """
    path = Path(name_or_path)
    if path.suffix.lower() != ".toml":
        if str(name_or_path) not in builtin_profiles():
            raise ValueError(
                f"unknown printer profile {str(name_or_path)!r}; built in: "
                f"{', '.join(builtin_profiles())} (or give a .toml file)"
            )
        path = PROFILE_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise ValueError(f"printer profile file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"printer profile {path} is not valid TOML: {exc}") from None
    return parse_profile(data, str(path))
