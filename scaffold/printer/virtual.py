"""A Marlin-like virtual printer, with fault injection: the test fixture and ``--port virtual``.

The firmware model checks line numbers and checksums and answers as Marlin 2.x does (``ok``,
``Error:<why>, Last Line: L`` then ``Resend: L+1`` and ``ok``; a line whose number it already
accepted is refused the same way, so a duplicate is never executed twice), runs ``G4`` dwells in
(scaled) real time with ``echo:busy: processing`` keep-alives, halts on ``M112`` as soon as it
arrives (an emergency parser in front of the queue), tracks position, tool, each tool's valve and
pressure (by recognising the printer profile's own per-tool valve and pressure commands), and
records every command it executed.

Other firmwares' manners are options: the keep-alive's wording (``busy_text``, Marlin 1.x said
``busy: processing``), the wording of a line-number refusal (``line_number_error``, e.g.
Repetier's ``expected line {expected} got {got}``), refusing unnumbered commands
(``require_checksum``, Repetier's ``Missing checksum``), and, as faults, host action requests
(``//action:cancel`` when the user presses Stop on the printer) and a ``Resend:`` for a line
other than the one in flight.

It runs in a thread and is reached either in-process (:meth:`VirtualPrinter.serial`, a
pyserial-like object) or on a real pseudo-terminal (:meth:`VirtualPrinter.serve_pty`, a path any
serial program can open). Faults (:class:`Fault`) fire once, on the first arrival of a line
number.
"""

from __future__ import annotations

import os
import queue
import random
import re
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from scaffold.printer.profiles import PrinterProfile
from scaffold.printer.protocol import command_word, unframe, words

FAULT_KINDS = {
    "corrupt-line": "the line arrives with one byte damaged (checksum error, then Resend)",
    "lost-ok": "the line is executed but its ok is lost",
    "lost-line": "the line never arrives",
    "duplicate-line": "the line arrives twice",
    "resend": "the firmware asks for the line again without executing it; ok follows if ok=True",
    "reboot": "the firmware reboots as the line arrives (prints 'start'), the line not executed",
    "busy": "the line takes `seconds`, with 'busy: processing' every `interval`",
    "wait": "the line is lost; the idle firmware says 'wait' every `interval` until a line comes",
    "early-ok": "ok is sent as the line arrives, before its dwell runs",
    "disconnect": "the connection drops as the line arrives (the firmware keeps its state)",
    "garbage": "noise bytes (not UTF-8) arrive before the answer to the line",
    "error": "the line is executed, then 'Error:' without a Resend (a firmware fault)",
    "action": "the printer says '//action:<action>' (its Stop/Pause/Resume), then runs the line",
    "resend-other": "the firmware asks for line `line + ask` instead (not executed), ok follows",
}
"""Fault kind -> what happens to the line it is attached to."""


@dataclass(frozen=True, kw_only=True)
class Fault:
    """A fault injected once, on the first arrival of line ``N<line>``.

    Attributes
    ----------
    kind : str
        One of :data:`FAULT_KINDS`.
    line : int
        The protocol line number (after ``M110 N0`` the first job line is 1).
    seconds : float [s]
        ``busy``: how long the line takes.
    interval : float [s]
        ``busy``: keep-alive period; ``wait``: period of the ``wait`` lines.
    ok : bool
        ``resend``: whether ``ok`` follows the ``Resend:`` line.
    reappear_s : float or None [s]
        ``disconnect``: the port comes back after this long (a pty behind a stable link).
    action : str
        ``action``: what the printer asks the host (``'cancel'``, ``'pause'``, ``'resume'``).
    ask : int
        ``resend-other``: the line asked for, relative to ``line`` (2: one ahead of the next).
    """

    kind: str
    line: int
    seconds: float = 0.5
    interval: float = 0.1
    ok: bool = True
    reappear_s: float | None = None
    action: str = "cancel"
    ask: int = 2

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {self.kind!r}; valid: {', '.join(FAULT_KINDS)}")
        if self.line < 1:
            raise ValueError(f"fault line must be >= 1, got {self.line}")


@dataclass(frozen=True, kw_only=True)
class Executed:
    """A command the virtual firmware executed, with the state right after it.

    Attributes
    ----------
    number : int or None
        Its ``N`` line number (``None`` if sent unnumbered).
    command : str
    position : (3,) tuple of float [mm]
        X, Y, Z after the command.
    valve_open : bool
        Whether any tool's valve is open.
    pressure_kpa : float [kPa]
        The highest pressure set on any tool.
    open_tools : frozenset of int
        The tools whose valve is open.
    boot : int
        How many times the firmware had rebooted before (0 for the first power-on).
    """

    number: int | None
    command: str
    position: tuple[float, float, float]
    valve_open: bool
    pressure_kpa: float
    boot: int
    open_tools: frozenset = frozenset()


class VirtualPrinter:
    """A Marlin-like firmware simulator.

    Parameters
    ----------
    profile : PrinterProfile
        Its valve and pressure commands are what the simulator recognises as such.
    faults : sequence of Fault
    advanced_ok : bool
        Answer ``ok N<last> P<planner> B<buffer>`` (Marlin's ADVANCED_OK) instead of ``ok``.
    ok_after_resend : bool
        Send ``ok`` after each ``Resend:`` (Marlin does).
    time_scale : float
        Factor on dwell times (0: dwells take no time, for dry runs).
    motion_scale : float
        Factor on move times (distance / feed rate; 0: moves take no time). Moves queue in a
        16-block planner as in Marlin: ``ok`` comes when a move is queued, waits for a free
        block when the planner is full, and ``M400``/``G4``/``G28`` first wait for the queue.
    keepalive_s : float [s]
        Period of the keep-alive during a dwell or a wait for moves (Marlin's host keep-alive).
    busy_text : str
        The keep-alive: ``'echo:busy: processing'`` (Marlin 2.x), ``'busy: processing'`` (1.x).
    line_number_error : str
        The refusal of a line with the wrong number; ``{last}`` (the last line accepted),
        ``{expected}`` and ``{got}`` are filled in. Marlin: ``'Line Number is not Last Line
        Number+1, Last Line: {last}'``; Repetier: ``'expected line {expected} got {got}'``.
    require_checksum : bool
        Refuse unnumbered commands with ``Error:<checksum_error>`` (and no ``ok``).
    checksum_error : str
    seed : int
        For the noise of the ``garbage`` fault.
    """

    def __init__(
        self,
        profile: PrinterProfile,
        *,
        faults: Sequence[Fault] = (),
        advanced_ok: bool = False,
        ok_after_resend: bool = True,
        time_scale: float = 1.0,
        motion_scale: float = 0.0,
        keepalive_s: float = 2.0,
        busy_text: str = "echo:busy: processing",
        line_number_error: str = "Line Number is not Last Line Number+1, Last Line: {last}",
        require_checksum: bool = False,
        checksum_error: str = "Missing checksum",
        seed: int = 0,
    ):
        self.profile = profile
        self.faults = tuple(faults)
        self.advanced_ok = advanced_ok
        self.ok_after_resend = ok_after_resend
        self.time_scale = float(time_scale)
        self.motion_scale = float(motion_scale)
        self.keepalive_s = float(keepalive_s)
        self.busy_text = busy_text
        self.line_number_error = line_number_error
        self.require_checksum = require_checksum
        self.checksum_error = checksum_error
        self._rng = random.Random(seed)
        self._fired: set[int] = set()
        self.executed: list[Executed] = []
        """Every command executed, in order."""
        self.received: list[str] = []
        """Every line that arrived, as it arrived (before faults)."""
        self.boots = 0
        self.halted = False
        self.connected = True
        self._stopping = False
        self._emit: Callable[[bytes], None] = lambda data: None
        self._hangup: Callable[..., None] = lambda reappear_s=None: None
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._partial = b""
        self._kill = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._wait_every: float | None = None
        self._reset_state()

    # ---- state ---------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self.last_n = 0
        self.feed: float | None = None
        self._planner: deque[float] = deque()
        self._hold_until = 0.0
        self.position = [0.0, 0.0, 0.0]
        self.relative = False
        self.tool = 0
        self.open_tools: set[int] = set()
        self.pressure: dict[int, float] = {}

    @property
    def valve_open(self) -> bool:
        """Whether any valve is open."""
        return bool(self.open_tools)

    @property
    def pressure_kpa(self) -> float:
        """The highest pressure set on any tool [kPa]."""
        return max(self.pressure.values(), default=0.0)

    def job_commands(self, boot: int | None = None) -> list[str]:
        """The numbered commands executed (those of a job), optionally of one boot only."""
        return [
            e.command
            for e in self.executed
            if e.number is not None and (boot is None or e.boot == boot)
        ]

    # ---- transports ----------------------------------------------------------------------------
    def serial(self, *, timeout: float = 0.05) -> VirtualSerial:
        """A pyserial-like port connected to this printer in this process (starts the firmware)."""
        port = VirtualSerial(self, timeout=timeout)
        self.start()
        return port

    def serve_pty(
        self, *, wire_baud: int | None = None, link: str | os.PathLike | None = None
    ) -> PtyServer:
        """Serve this printer on a new pseudo-terminal (starts the firmware); see
        :class:`PtyServer` for ``wire_baud`` (a pty does not throttle) and ``link``."""
        server = PtyServer(self, wire_baud=wire_baud, link=link)
        self.start()
        return server

    def attach(self, emit: Callable[[bytes], None], hangup: Callable[..., None]) -> None:
        """Connect a transport: ``emit(bytes)`` sends to the host, ``hangup(reappear_s=None)``
        drops the link (and, where the transport can, brings it back after ``reappear_s``)."""
        self._emit, self._hangup = emit, hangup

    def start(self) -> None:
        """Start the firmware thread (the transports do; a custom transport calls it after
        :meth:`attach`)."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._firmware, name="virtual-printer", daemon=True
            )
            self._thread.start()
            self._say("start", "echo:Marlin 2.1 (warp-scaffold virtual printer)")

    def stop(self) -> None:
        """Stop the firmware thread."""
        self._stopping = True
        self._kill.set()
        self._queue.put(None)
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def receive(self, data: bytes) -> None:
        """Bytes from the host. ``M112`` acts at once (emergency parser); other lines are queued."""
        self._partial += data
        *lines, self._partial = re.split(rb"\r?\n|\r", self._partial)
        for raw in lines:
            text = raw.decode("latin-1").strip()
            if not text:
                continue
            self.received.append(text)
            if re.search(r"(^|\s)M112(\s|\*|$)", text, re.IGNORECASE):
                self._kill_now(text)
                continue
            self._queue.put(text)

    # ---- output --------------------------------------------------------------------------------
    def _say(self, *lines: str) -> None:
        if self.connected:
            self._emit("".join(f"{s}\n" for s in lines).encode("latin-1"))

    def _ok(self, extra: str = "") -> None:
        text = f"ok N{self.last_n} P15 B3" if self.advanced_ok else "ok"
        self._say(f"{text} {extra}".strip())

    def _reject(self, why: str) -> None:
        self._say(f"Error:{why}, Last Line: {self.last_n}", f"Resend: {self.last_n + 1}")
        if self.ok_after_resend:
            self._ok()

    def _reject_number(self, got: int) -> None:
        last = self.last_n
        text = self.line_number_error.format(last=last, expected=last + 1, got=got)
        self._say(f"Error:{text}", f"Resend: {last + 1}")
        if self.ok_after_resend:
            self._ok()

    def _kill_now(self, text: str) -> None:
        # Marlin's kill(): motion and heaters stop, the firmware refuses everything after. Output
        # pins set with M42 keep their level, so the valve stays as it was.
        with self._lock:
            self.halted = True
            self.executed.append(self._record(None, text))
        self._kill.set()
        self._say("Error:Printer halted. kill() called!")

    def _drop(self, reappear_s: float | None = None) -> None:
        self.connected = False
        self._hangup(reappear_s)

    # ---- firmware loop -------------------------------------------------------------------------
    def _firmware(self) -> None:
        while True:
            try:
                raw = self._queue.get(timeout=self._wait_every)
            except queue.Empty:
                if not self.halted:
                    self._say("wait")
                continue
            if raw is None or self._stopping:
                return
            self._wait_every = None
            if self.halted or not self.connected:
                continue
            m = re.match(r"[Nn](\d+)", raw)
            fault = None
            if m:
                n = int(m.group(1))
                fault = next((f for f in self.faults if f.line == n), None)
                if fault is not None and n in self._fired:
                    fault = None
                if fault is not None:
                    self._fired.add(n)
            if fault is None:
                self._handle(raw)
            else:
                getattr(self, _FAULT_ACTIONS[fault.kind])(raw, fault)

    def _fault_corrupt(self, raw: str, fault: Fault) -> None:
        i = len(raw) // 2
        self._handle(raw[:i] + chr(ord(raw[i]) ^ 0x04) + raw[i + 1 :])

    def _fault_lost_ok(self, raw: str, fault: Fault) -> None:
        self._handle(raw, ok=False)

    def _fault_lost_line(self, raw: str, fault: Fault) -> None:
        pass

    def _fault_duplicate(self, raw: str, fault: Fault) -> None:
        self._handle(raw)
        self._handle(raw)

    def _fault_resend(self, raw: str, fault: Fault) -> None:
        self._say(f"Resend: {self.last_n + 1}")
        if fault.ok:
            self._ok()

    def _fault_reboot(self, raw: str, fault: Fault) -> None:
        while not self._queue.empty():
            self._queue.get_nowait()
        with self._lock:
            self._reset_state()
            self.boots += 1
        self._say("start", "echo:Marlin 2.1 (warp-scaffold virtual printer)")

    def _fault_busy(self, raw: str, fault: Fault) -> None:
        self._handle(raw, busy_s=fault.seconds, busy_every=fault.interval)

    def _fault_wait(self, raw: str, fault: Fault) -> None:
        self._wait_every = fault.interval

    def _fault_early_ok(self, raw: str, fault: Fault) -> None:
        self._handle(raw, early_ok=True)

    def _fault_disconnect(self, raw: str, fault: Fault) -> None:
        self._drop(fault.reappear_s)

    def _fault_garbage(self, raw: str, fault: Fault) -> None:
        noise = bytes(self._rng.choice((0xFF, 0xFE, 0x80, 0x00, 0x9C, 0xE2)) for _ in range(12))
        self._emit(noise + b"\n" + bytes([0xC3, 0x28]) + b"\r\n")
        self._handle(raw)

    def _fault_error(self, raw: str, fault: Fault) -> None:
        self._handle(raw, ok=False)
        self._say("Error:Heater or sensor fault (virtual)")
        self._ok()

    def _fault_action(self, raw: str, fault: Fault) -> None:
        self._say(f"//action:{fault.action}")
        self._handle(raw)

    def _fault_resend_other(self, raw: str, fault: Fault) -> None:
        asked = fault.line + fault.ask
        self._say(f"Error:Line Number is not Last Line Number+1, Last Line: {asked - 1}")
        self._say(f"Resend: {asked}")
        self._ok()

    def _handle(
        self,
        raw: str,
        *,
        ok: bool = True,
        early_ok: bool = False,
        busy_s: float = 0.0,
        busy_every: float = 2.0,
    ) -> None:
        try:
            fr = unframe(raw)
        except ValueError:
            self._reject("Line Number or checksum not readable")
            return
        command = fr.command
        is_m110 = command_word(command) == "M110"
        if fr.number is not None:
            if fr.checksum_ok is None:
                self._reject("No Checksum with line number")
                return
            if not fr.checksum_ok:
                self._reject("checksum mismatch")
                return
            if not is_m110 and fr.number != self.last_n + 1:
                self._reject_number(fr.number)
                return
            self.last_n = fr.number
        elif fr.checksum_ok is not None:
            self._reject("No Line Number with checksum")
            return
        elif self.require_checksum:
            self._say(f"Error:{self.checksum_error}")
            return
        if is_m110:
            self.last_n = int(words(command).get("N", fr.number or 0))
            self._ok()
            return
        if early_ok and ok:
            self._ok()
        extra = self._execute(fr.number, command)
        if busy_s > 0:
            self._sleep(busy_s, busy_every, scaled=False)
        if ok and not early_ok and not self.halted and not self._stopping:
            self._ok(extra)

    def _sleep(self, seconds: float, every: float, *, scaled: bool = True) -> None:
        end = time.monotonic() + seconds * (self.time_scale if scaled else 1.0)
        while not self._kill.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return
            if self._kill.wait(min(left, every)):
                return
            if end - time.monotonic() > 0:
                self._say(self.busy_text)

    def _record(self, number: int | None, command: str) -> Executed:
        return Executed(
            number=number,
            command=command,
            position=tuple(self.position),
            valve_open=self.valve_open,
            pressure_kpa=self.pressure_kpa,
            boot=self.boots,
            open_tools=frozenset(self.open_tools),
        )

    def _execute(self, number: int | None, command: str) -> str:
        """Run one command; returns text to append to its ``ok`` (M105's temperatures)."""
        extra = ""
        with self._lock:
            what = self.profile.classify(command)
            if what is not None:
                kind, tool, kpa = what
                if kind == "open":
                    self.open_tools.add(tool)
                elif kind == "close":  # a valve shared by several tools closes for all
                    for t in self.profile.tools:
                        cmds = self.profile.valve_commands(t, opened=False)
                        if command.strip().upper() in (c.upper() for c in cmds):
                            self.open_tools.discard(t.number)
                else:
                    self.pressure[tool] = kpa
            else:
                action = _COMMANDS.get(command_word(command))
                if action is None:
                    self._say(f'echo:Unknown command: "{command}"')
                else:
                    extra = getattr(self, action)(command) or ""
            if command_word(command) in ("M400", "G4", "G28"):
                self._hold_until = self._planner[-1] if self._planner else 0.0
                self._planner.clear()
            self.executed.append(self._record(number, command))
            hold, self._hold_until = self._hold_until, 0.0
        if hold > time.monotonic():
            self._sleep(hold - time.monotonic(), self.keepalive_s, scaled=False)
        if command_word(command) == "G4":
            w = words(command)
            self._sleep(w.get("S", 0.0) + w.get("P", 0.0) / 1000.0, self.keepalive_s)
        return extra

    def _cmd_move(self, command: str) -> None:
        w = words(command)
        start = list(self.position)
        for axis, letter in enumerate("XYZ"):
            if letter in w:
                self.position[axis] = (
                    self.position[axis] + w[letter] if self.relative else w[letter]
                )
        self.feed = w.get("F", self.feed)
        distance = sum((a - b) ** 2 for a, b in zip(start, self.position, strict=True)) ** 0.5
        if self.motion_scale > 0 and distance > 0:
            now = time.monotonic()
            while self._planner and self._planner[0] <= now:
                self._planner.popleft()
            if len(self._planner) >= PLANNER_BLOCKS:
                self._hold_until = self._planner.popleft()  # wait for a free block
            begin = max(now, self._planner[-1] if self._planner else now, self._hold_until)
            seconds = 60.0 * distance / (self.feed or 600.0) * self.motion_scale
            self._planner.append(begin + seconds)

    def _cmd_set_position(self, command: str) -> None:
        w = words(command)
        for axis, letter in enumerate("XYZ"):
            if letter in w:
                self.position[axis] = w[letter]

    def _cmd_home(self, command: str) -> None:
        w = words(command)
        for axis, letter in enumerate("XYZ"):
            if letter in w or not w:
                self.position[axis] = 0.0

    def _cmd_absolute(self, command: str) -> None:
        self.relative = False

    def _cmd_relative(self, command: str) -> None:
        self.relative = True

    def _cmd_tool(self, command: str) -> None:
        self.tool = int(command_word(command)[1:])

    def _cmd_nothing(self, command: str) -> None:
        return None

    def _cmd_temperature(self, command: str) -> str:
        return "T:25.00 /0.00 B:25.00 /0.00 @:0 B@:0"


PLANNER_BLOCKS = 16
"""Moves the firmware model's planner holds (Marlin's default ``BLOCK_BUFFER_SIZE``)."""

_COMMANDS = {
    "G0": "_cmd_move",
    "G1": "_cmd_move",
    "G4": "_cmd_nothing",
    "G21": "_cmd_nothing",
    "G28": "_cmd_home",
    "G90": "_cmd_absolute",
    "G91": "_cmd_relative",
    "G92": "_cmd_set_position",
    "M42": "_cmd_nothing",
    "M82": "_cmd_nothing",
    "M84": "_cmd_nothing",
    "M105": "_cmd_temperature",
    "M400": "_cmd_nothing",
    "T0": "_cmd_tool",
    "T1": "_cmd_tool",
}
"""Command word -> handler method of the firmware model (others: 'Unknown command', still ok)."""

_FAULT_ACTIONS = {
    "corrupt-line": "_fault_corrupt",
    "lost-ok": "_fault_lost_ok",
    "lost-line": "_fault_lost_line",
    "duplicate-line": "_fault_duplicate",
    "resend": "_fault_resend",
    "reboot": "_fault_reboot",
    "busy": "_fault_busy",
    "wait": "_fault_wait",
    "early-ok": "_fault_early_ok",
    "disconnect": "_fault_disconnect",
    "garbage": "_fault_garbage",
    "error": "_fault_error",
    "action": "_fault_action",
    "resend-other": "_fault_resend_other",
}


class VirtualSerial:
    """A pyserial-like port wired to a :class:`VirtualPrinter` in this process.

    Implements what the link uses of ``serial.Serial``: ``write``, ``read``, ``in_waiting``,
    ``reset_input_buffer``, ``close``, ``timeout``, ``is_open``, ``port``.
    """

    def __init__(self, printer: VirtualPrinter, *, timeout: float = 0.05):
        self.printer = printer
        self.timeout = timeout
        self.port = "virtual"
        self.is_open = True
        self._buf = bytearray()
        self._cv = threading.Condition()
        self._hung = False
        printer.attach(self._from_printer, self._hang)

    def _from_printer(self, data: bytes) -> None:
        with self._cv:
            self._buf += data
            self._cv.notify_all()

    def _hang(self, reappear_s: float | None = None) -> None:
        with self._cv:
            self._hung = True
            self._cv.notify_all()

    def _check(self) -> None:
        import serial

        if not self.is_open:
            raise serial.PortNotOpenError()
        if self._hung:
            raise serial.SerialException("virtual printer disconnected")

    def write(self, data: bytes) -> int:
        self._check()
        self.printer.receive(bytes(data))
        return len(data)

    def read(self, size: int = 1) -> bytes:
        end = time.monotonic() + (self.timeout or 0.0)
        with self._cv:
            while not self._buf:
                self._check()
                left = end - time.monotonic()
                if left <= 0:
                    return b""
                self._cv.wait(left)
            out = bytes(self._buf[:size])
            del self._buf[:size]
            return out

    @property
    def in_waiting(self) -> int:
        self._check()
        return len(self._buf)

    def reset_input_buffer(self) -> None:
        with self._cv:
            self._buf.clear()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False
        self.printer.stop()


class PtyServer:
    """A :class:`VirtualPrinter` on a pseudo-terminal (``os.openpty``), served from a thread.

    ``port`` is the path to open with ``serial.serial_for_url``: the terminal (``/dev/pts/N``),
    or ``link``, a symbolic link to it that stays put when the terminal is replaced (as a udev
    ``/dev/serial/by-id/...`` name does when a USB adapter comes back). A pty moves bytes as
    fast as it can, whatever the baud rate; ``wire_baud`` delays each chunk by its time on a
    wire at that rate (8N1), both ways. The ``disconnect`` fault closes the terminal, so the
    host sees a device that went away; with ``reappear_s`` a new terminal takes its place
    behind ``link`` after that many seconds, the firmware still running.
    """

    def __init__(
        self,
        printer: VirtualPrinter,
        *,
        wire_baud: int | None = None,
        link: str | os.PathLike | None = None,
    ):
        self.printer = printer
        self._byte_s = 10.0 / wire_baud if wire_baud else 0.0  # 8N1: 10 bits a byte
        self._link = os.fspath(link) if link is not None else None
        self._wlock = threading.Lock()
        self._stopped = False
        self._open()
        printer.attach(self._write, self._hangup)

    def _open(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.device = os.ttyname(self._slave)
        if self._link is not None:
            tmp = f"{self._link}.new"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.device, tmp)
            os.replace(tmp, self._link)
        self.port = self._link if self._link is not None else self.device
        self._closed = threading.Event()
        self._thread = threading.Thread(
            target=self._serve, args=(self._master, self._closed), daemon=True
        )
        self._thread.start()

    def _serve(self, master: int, closed: threading.Event) -> None:
        while not closed.is_set():
            try:
                ready, _, _ = select.select([master], [], [], 0.05)
                if ready and not closed.is_set():
                    data = os.read(master, 4096)
                    if data:
                        if self._byte_s:
                            time.sleep(len(data) * self._byte_s)
                        self.printer.receive(data)
            except OSError:
                return

    def _write(self, data: bytes) -> None:
        if self._byte_s:
            time.sleep(len(data) * self._byte_s)
        with self._wlock:
            if self._closed.is_set():
                return
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                except OSError:
                    return
                view = view[n:]

    def _hangup(self, reappear_s: float | None = None) -> None:
        with self._wlock:
            if not self._closed.is_set():
                self._closed.set()
                os.close(self._master)
                os.close(self._slave)
                if self._link is not None and os.path.lexists(self._link):
                    os.unlink(self._link)
        if reappear_s is not None and not self._stopped:
            threading.Timer(reappear_s, self._reappear).start()

    def _reappear(self) -> None:
        with self._wlock:
            if self._stopped:
                return
            self._open()
        self.printer.connected = True

    def close(self) -> None:
        """Stop the printer and close the terminal."""
        self._stopped = True
        self.printer.stop()
        self._hangup()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> PtyServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
