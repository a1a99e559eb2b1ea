"""The Marlin/RepRap serial protocol as pure functions: job lines, framing, checksums, responses.

A job line is sent as ``N<n> <command>*<checksum>``, the checksum being the XOR of every byte
before ``*``. The firmware answers each line with ``ok`` (possibly ``ok T:.. B:..`` or the
advanced ``ok N<n> P<planner> B<buffer>``), asks for a line again with ``Resend: n`` / ``rs n``
(usually after an ``Error:`` line naming the last line it accepted), reports long work with
``busy: processing`` (Marlin 1.x) or ``echo:busy: processing`` / ``echo:busy: paused for user``
(Marlin 2.x), idleness with ``wait``, a (re)boot with ``start``, and asks the host to act with
``//action:cancel`` / ``//action:pause`` / ``//action:resume`` (the printer's own Stop and Pause
buttons; Klipper writes ``// action:...``).

Firmwares word their refusals differently; :func:`expected_line` reads the line a refusal asks
for from the known wordings (Marlin and Prusa ``Line Number is not Last Line Number+1, Last
Line: L``, Repetier ``expected line X got Y``), and :func:`is_checksum_required` tells a firmware
that refuses unnumbered commands (Repetier's ``Missing checksum``, Marlin's ``No Checksum with
line number``).

Nothing here reads or writes a port; :mod:`scaffold.printer.link` does.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field

# Commands whose ``ok`` can take long, with the extra time a host should allow for them [s].
# ``G4`` is timed from its own ``S``/``P`` words (see :func:`expected_duration_s`); the wait of
# ``M400`` for queued moves is estimated by the link from the moves it sent.
LONG_COMMANDS = {
    "G28": 120.0,  # homing
    "G29": 600.0,  # bed probing
    "M109": 900.0,  # wait for hotend temperature
    "M190": 900.0,  # wait for bed temperature
    "M303": 900.0,  # PID autotune
}
"""Command word -> extra ok-timeout allowance [s] (an upper bound of how long it may take)."""

_COMMENT = re.compile(r"\([^)]*\)|;.*$")


@dataclass(frozen=True, kw_only=True)
class JobLine:
    """One command of a job.

    Attributes
    ----------
    index : int
        Position in the job, from 0.
    source_line : int
        Line number in the G-code file, from 1.
    command : str
        The command with comments and surrounding blanks removed.
    """

    index: int
    source_line: int
    command: str


def strip_comment(line: str) -> str:
    """``line`` without ``; ...`` and ``( ... )`` comments and surrounding whitespace."""
    return _COMMENT.sub("", line).strip()


def job_lines(text: str | Iterable[str]) -> list[JobLine]:
    """The commands of a G-code program, comments and blank lines dropped.

    Parameters
    ----------
    text : str or iterable of str
        The whole program, or its lines.

    Raises
    ------
    ValueError
        A command contains ``*`` (a checksum is added by the link, not written in the file) or a
        leading ``N`` line number (numbering is the link's job), or is not ASCII.
    """
    lines = text.splitlines() if isinstance(text, str) else list(text)
    out: list[JobLine] = []
    for number, raw in enumerate(lines, start=1):
        command = strip_comment(raw)
        if not command:
            continue
        if not command.isascii():
            raise ValueError(f"line {number}: {command!r} is not ASCII; G-code must be ASCII")
        if "*" in command or re.match(r"[Nn]\d", command):
            raise ValueError(
                f"line {number}: {command!r} already has a line number or checksum; give plain "
                "commands, the link numbers them"
            )
        out.append(JobLine(index=len(out), source_line=number, command=command))
    return out


def checksum(payload: str) -> int:
    """The XOR of the ASCII bytes of ``payload`` (0-255)."""
    value = 0
    for byte in payload.encode("ascii"):
        value ^= byte
    return value


def frame(number: int, command: str) -> str:
    """``N<number> <command>*<checksum>`` (no line ending)."""
    payload = f"N{number} {command}"
    return f"{payload}*{checksum(payload)}"


@dataclass(frozen=True, kw_only=True)
class Frame:
    """A line as the firmware reads it.

    Attributes
    ----------
    number : int or None
        The ``N`` line number, ``None`` for an unnumbered line.
    command : str
    checksum_ok : bool or None
        Whether the checksum matched; ``None`` where the line had none.
    """

    number: int | None
    command: str
    checksum_ok: bool | None


def unframe(line: str) -> Frame:
    """Split a received line into number, command and checksum verdict (firmware side).

    Raises
    ------
    ValueError
        The line number or checksum is not a number.
    """
    line = line.strip()
    checksum_ok = None
    if "*" in line:
        payload, _, given = line.rpartition("*")
        if not given.strip().isdigit():
            raise ValueError(f"checksum {given!r} is not a number")
        checksum_ok = payload.isascii() and checksum(payload) == int(given)
        line = payload
    m = re.match(r"[Nn](-?\d+)\s*", line)  # printcore resets with N-1 M110 N-1
    if m:
        return Frame(
            number=int(m.group(1)), command=line[m.end() :].strip(), checksum_ok=checksum_ok
        )
    if line[:1] in "Nn" and line:
        raise ValueError(f"line number in {line!r} is not a number")
    return Frame(number=None, command=line.strip(), checksum_ok=checksum_ok)


def command_word(command: str) -> str:
    """The command's letter and number, upper case: ``'g01 x2'`` -> ``'G1'``."""
    m = re.match(r"\s*([A-Za-z])\s*(\d+)", command)
    if not m:
        return command.split()[0].upper() if command.split() else ""
    return f"{m.group(1).upper()}{int(m.group(2))}"


def words(command: str) -> dict[str, float]:
    """The letter -> value words after the command word: ``'G1 X2 F600'`` -> ``{X: 2, F: 600}``."""
    out: dict[str, float] = {}
    for letter, value in re.findall(r"([A-Za-z])\s*([-+]?\d*\.?\d+)", command)[1:]:
        out[letter.upper()] = float(value)
    return out


def expected_duration_s(command: str) -> float:
    """How long the firmware may legitimately take before answering ``command`` [s].

    ``G4 S<s>`` / ``G4 P<ms>`` dwell for their time; the commands in :data:`LONG_COMMANDS`
    (homing, probing, waits for temperatures) get their allowance; anything else 0 (the time
    queued moves add is the link's to estimate).
    """
    word = command_word(command)
    if word == "G4":
        w = words(command)
        return w.get("S", 0.0) + w.get("P", 0.0) / 1000.0
    return LONG_COMMANDS.get(word, 0.0)


@dataclass(frozen=True, kw_only=True)
class Response:
    """A line from the firmware, classified.

    Attributes
    ----------
    kind : {'ok', 'resend', 'error', 'busy', 'wait', 'start', 'temperature', 'action', 'echo', \
            'other'}
    text : str
        The line as received (decoded, stripped).
    line : int or None
        ``resend``: the line asked for; ``ok``: the ``N`` of an advanced ok; ``error``: the
        ``Last Line:`` the firmware names.
    temperatures : dict
        ``'T'``, ``'B'``, ``'T0'``... -> (current, target) [degC] from ``ok T:..`` or a report.
    planner_free, buffer_free : int or None
        Advanced ``ok``: free planner and command-buffer slots.
    action : str or None
        ``action``: the host action asked for, lower case (``'cancel'``, ``'pause'``, ...).
    """

    kind: str
    text: str
    line: int | None = None
    temperatures: dict = field(default_factory=dict)
    planner_free: int | None = None
    buffer_free: int | None = None
    action: str | None = None


_TEMP = re.compile(r"\b([TB]\d?):\s*([-\d.]+)\s*(?:/\s*([-\d.]+))?")
_RESEND = re.compile(r"^(?:resend|rs)\b[:\s]*N?:?\s*(\d+)", re.IGNORECASE)
_LAST_LINE = re.compile(r"last\s*line\s*:?\s*(\d+)", re.IGNORECASE)
_ADVANCED_OK = re.compile(r"\bN(\d+)\s+P(\d+)\s+B(\d+)")
_ACTION = re.compile(r"^//\s*action:\s*(\w+)", re.IGNORECASE)
_EXPECTED = (
    # (pattern, offset): the line asked for is the number + offset.
    (re.compile(r"expected\s+line\s*:?\s*(\d+)", re.IGNORECASE), 0),  # Repetier
    (re.compile(r"expected\s*:?\s*N?(\d+)", re.IGNORECASE), 0),
    (re.compile(r"last\s*line\s*(?:number)?\s*:?\s*(\d+)", re.IGNORECASE), 1),  # Marlin
)
_LINE_NUMBER_ERROR = re.compile(
    r"line\s*number\s*is\s*not|expected\s+line|wrong\s+line\s*number|"
    r"line\s*number\s*(?:error|mismatch)|out\s+of\s+(?:sequence|order)",
    re.IGNORECASE,
)
_CHECKSUM_REQUIRED = re.compile(
    r"missing\s+checksum|no\s+checksum|checksum\s+(?:is\s+)?(?:required|missing)", re.IGNORECASE
)

# Response kinds, tried in order: name -> test on the stripped line. ``ok`` first (an ``ok`` may
# carry temperatures), ``start`` only as the whole line (Marlin's boot line).
RESPONSE_KINDS = {
    "ok": lambda s: s == "ok" or s.startswith("ok ") or s.startswith("ok:"),
    "resend": lambda s: _RESEND.match(s) is not None,
    "error": lambda s: s.lower().startswith("error") or s.startswith("!!"),
    "busy": lambda s: s.lower().startswith(("busy:", "echo:busy:")),
    "wait": lambda s: s == "wait",
    "start": lambda s: s == "start",
    "temperature": lambda s: _TEMP.search(s) is not None and s.lstrip().startswith(("T:", "T0:")),
    "action": lambda s: _ACTION.match(s) is not None,
    "echo": lambda s: s.startswith(("echo:", "//")),
}
"""Response kind -> predicate on the stripped line ('other' where none matches)."""


def _temperatures(text: str) -> dict:
    return {
        m.group(1): (float(m.group(2)), float(m.group(3)) if m.group(3) else None)
        for m in _TEMP.finditer(text)
    }


def parse_response(raw: str | bytes) -> Response:
    """Classify one line from the firmware (bytes are decoded leniently: noise is 'other')."""
    text = raw.decode("ascii", errors="replace") if isinstance(raw, bytes) else raw
    text = text.strip()
    kind = next((k for k, test in RESPONSE_KINDS.items() if test(text)), "other")
    if kind == "ok":
        m = _ADVANCED_OK.search(text)
        return Response(
            kind="ok",
            text=text,
            line=int(m.group(1)) if m else None,
            temperatures=_temperatures(text),
            planner_free=int(m.group(2)) if m else None,
            buffer_free=int(m.group(3)) if m else None,
        )
    if kind == "resend":
        return Response(kind="resend", text=text, line=int(_RESEND.match(text).group(1)))
    if kind == "error":
        m = _LAST_LINE.search(text)
        return Response(kind="error", text=text, line=int(m.group(1)) if m else None)
    if kind == "temperature":
        return Response(kind=kind, text=text, temperatures=_temperatures(text))
    if kind == "action":
        return Response(kind=kind, text=text, action=_ACTION.match(text).group(1).lower())
    return Response(kind=kind, text=text)


def is_line_number_error(text: str) -> bool:
    """Whether an ``Error:`` line says a line arrived with the wrong number (a duplicate or a gap),
    as opposed to a damaged line (checksum) or a fault, in any of the known wordings."""
    return _LINE_NUMBER_ERROR.search(text) is not None


def expected_line(text: str) -> int | None:
    """The line number a refusal asks for, from the known wordings: ``Last Line: L`` (Marlin,
    Prusa; asks for L + 1), ``expected line X got Y`` (Repetier; asks for X). ``None`` where the
    text names none."""
    for pattern, offset in _EXPECTED:
        m = pattern.search(text)
        if m:
            return int(m.group(1)) + offset
    return None


def is_checksum_required(text: str) -> bool:
    """Whether an ``Error:`` line refuses a command for having no checksum (firmware that takes
    only numbered, checksummed lines)."""
    return _CHECKSUM_REQUIRED.search(text) is not None
