"""The printer link: stream a job to Marlin-style firmware over serial, survive link faults, and
fail safe for a pneumatic head.

One numbered line is in flight at a time. Its ``ok`` is the only proof it was executed, so the
link counts a job line as executed only on that proof, and recovers every other case without
ever sending a line the firmware could execute twice:

- ``Resend: n`` for the line in flight: sent again (the trailing ``ok`` that Marlin adds is
  absorbed, not taken as the answer). ``Resend: n+1``: the firmware already has line ``n`` (its
  ``ok`` was lost), so ``n`` is done. A line-number refusal asking for ``n`` answers a stale
  duplicate of an earlier line and is ignored: the expected line is read from the known
  wordings (:func:`~scaffold.printer.protocol.expected_line`), and where a firmware words it
  otherwise, a refusal the link owes for a copy it sent again is counted off instead (so no line
  is ever sent twice because of a wording). A request for an older line would be a replay, one
  for a line ahead was never sent: either stops the job.
- No answer within the ok-timeout (longer by the time a dwell or homing may take, by the moves
  still in the firmware's planner that ``M400``/``G4`` wait for, and by what is left of an
  earlier dwell the firmware acknowledged early): the line is sent again
  with the same number; Marlin refuses a line number it already accepted, so it runs at most
  once. After ``max_retries`` such timeouts the job stops.
- ``busy:`` and Marlin 2's ``echo:busy: processing`` / ``paused for user`` extend the deadline;
  ``wait`` (an idle firmware) makes the link send the line again at once; ``Error:`` without a
  following ``Resend`` stops the job; ``start`` (a reboot) stops it and nothing is replayed.
- ``//action:cancel`` (the printer's own Stop) stops the job after the line in flight;
  ``//action:pause`` / ``//action:resume`` pause and resume it as :meth:`PrinterLink.pause` does.

Every ``ok`` is matched to the command it answers: the trailing ``ok`` of a refusal is absorbed
with it, a line whose fate is unknown is settled by a numbered ``M105`` probe whose own answer
is told by the temperatures it carries (a stale ``ok`` does not carry them), and the safe state
counts as acknowledged only when an ``M105`` sent after it is answered (the firmware works in
order, so everything before it was taken) with no refusal on the way.

On every stop, and after a finished job, the profile's safe commands (every valve closed, every
pressure off) are sent if the link is alive (after a disconnect, once the port could be
reopened): unnumbered, or numbered where the firmware takes only checksummed lines (detected on
:meth:`PrinterLink.connect`). :class:`JobReport` says exactly which job lines ran.

Klipper reads past line numbers and checksums and never refuses a line it already ran, so there
(profile ``firmware = "klipper"``) a line is never sent again: an unanswered line is waited for
``max_retries`` more ok-timeouts, then the job stops with that line uncertain (no probe either:
Klipper would run the probe's ``M105`` whatever it had).

Limits: one line in flight (advanced ``ok`` buffer counts are parsed, not used to send ahead);
without advanced ``ok`` line numbers, an ``ok`` the firmware sends twice for one line would be
taken for the next line's (it still runs once, but the count would run ahead).
The probe's and the safe state's ``M105`` are told by the temperatures their ``ok`` carries
(Marlin always reports ``T:``, ``T:0`` without a sensor); a firmware answering ``M105`` with a
bare ``ok`` leaves such a line uncertain and the safe state "sent, not acknowledged".
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from scaffold.printer.profiles import PrinterProfile
from scaffold.printer.protocol import (
    JobLine,
    Response,
    command_word,
    expected_duration_s,
    expected_line,
    frame,
    is_checksum_required,
    is_line_number_error,
    parse_response,
    words,
)

PLANNER_BLOCKS = 16
"""Moves a Marlin planner holds (``BLOCK_BUFFER_SIZE``): ``ok`` comes when a move is queued, so
up to this many may still be running when the host sends the next line."""

SYNC_COMMANDS = frozenset({"M400", "G4", "G28", "G29"})
"""Commands that first wait for every queued move to finish (Marlin's ``planner.synchronize``)."""


class PrinterError(Exception):
    """The job stopped because of the printer or the link."""


class PrinterTimeout(PrinterError):
    """The firmware did not answer in time, after the allowed retries."""


class PrinterRebooted(PrinterError):
    """The firmware rebooted (``start``) during the job."""


class PrinterDisconnected(PrinterError):
    """The serial port went away (unplugged, closed, I/O error)."""


@dataclass(kw_only=True)
class ModalState:
    """The state the executed lines of a job leave the machine in: what a pause restores and
    what resuming a stopped job from a later line sends again.

    Attributes
    ----------
    metric : bool
        ``G21`` (mm) rather than ``G20`` (inch).
    relative : bool
        ``G91`` positioning.
    feed : float or None [mm/min]
    position : list of 3 float [mm]
        X, Y, Z as far as known (absolute, after ``G28``/``G92`` and moves).
    known : list of 3 bool
        Which axes of ``position`` are known.
    tool : int
        The selected tool.
    open_valves : set of int
        Tools whose valve is open.
    pressure : dict
        Tool -> its last pressure command (as sent).
    """

    metric: bool = True
    relative: bool = False
    feed: float | None = None
    position: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    known: list = field(default_factory=lambda: [False, False, False])
    tool: int = 0
    open_valves: set = field(default_factory=set)
    pressure: dict = field(default_factory=dict)

    def follow(self, command: str, profile: PrinterProfile) -> float:
        """Update the state with an executed ``command``; returns the distance it moved [mm]."""
        word = command_word(command)
        w = words(command)
        what = profile.classify(command)
        if what is not None:
            kind, tool, _ = what
            if kind == "open":
                self.open_valves.add(tool)
            elif kind == "close":  # a valve shared by several tools closes for all of them
                upper = command.strip().upper()
                for t in profile.tools:
                    if upper in (c.upper() for c in profile.valve_commands(t, opened=False)):
                        self.open_valves.discard(t.number)
            else:
                self.pressure[tool] = command
            return 0.0
        if word in ("G20", "G21"):
            self.metric = word == "G21"
        elif word in ("G90", "G91"):
            self.relative = word == "G91"
        elif word in ("G0", "G1"):
            self.feed = w.get("F", self.feed)
            target = list(self.position)
            for i, a in enumerate("XYZ"):
                if a in w:
                    target[i] = self.position[i] + w[a] if self.relative else w[a]
                    self.known[i] = self.known[i] or not self.relative
            distance = sum((t - q) ** 2 for t, q in zip(target, self.position, strict=True))
            self.position = target
            return distance**0.5
        elif word == "G92":
            for i, a in enumerate("XYZ"):
                if a in w:
                    self.position[i], self.known[i] = w[a], True
        elif word == "G28":
            axes = [i for i, a in enumerate("XYZ") if a in command.upper()[3:]] or [0, 1, 2]
            for i in axes:
                self.position[i], self.known[i] = 0.0, True
        elif word.startswith("T") and word[1:].isdigit():
            self.tool = int(word[1:])
        return 0.0


def resume_commands(
    state: ModalState, profile: PrinterProfile, *, lift_mm: float = 5.0
) -> list[str]:
    """What to send before resuming a stopped job where ``state`` holds: units, tool and each
    tool's pressure again, the head lifted by ``lift_mm`` from wherever it is, moved over the
    position the job had reached and lowered onto it, the feed rate, the valves that were open
    (with the profile's open lead), and relative positioning if the job was in it.

    Raises
    ------
    ValueError
        The position the job had reached is not known (no ``G28`` or absolute move before).
    """
    if not all(state.known):
        missing = ", ".join(a for a, k in zip("XYZ", state.known, strict=True) if not k)
        raise ValueError(
            f"cannot resume: the head position before that line is not known ({missing} never "
            "homed or set absolutely by the lines before it)"
        )
    p = profile
    x, y, z = state.position
    out = ["G21" if state.metric else "G20", "G90", p.tool(state.tool).select]
    out += [state.pressure[t] for t in sorted(state.pressure)]
    out += ["G91", f"G1 Z{lift_mm:g} F{p.z_feed:g}", "G90"]
    out += [f"G0 X{x:.3f} Y{y:.3f} F{p.travel_feed:g}", f"G1 Z{z:.3f} F{p.z_feed:g}"]
    if state.feed is not None:
        out.append(f"G1 F{state.feed:g}")
    for t in sorted(state.open_valves):
        out += list(p.valve_commands(p.tool(t), opened=True))
        if p.open_lead_s > 0:
            out.append(p.fill(p.dwell, ms=p.open_lead_s * 1000.0))
    if state.relative:
        out.append("G91")
    return out


@dataclass(frozen=True, kw_only=True)
class JobReport:
    """What happened to a job.

    Attributes
    ----------
    total : int
        Job lines.
    executed : int
        Job lines known to have run: ``executed`` lines from ``start``, in order, each once.
    uncertain : int or None
        Index (from 0) of a line that may or may not have run (its answer never came).
    stopped : str or None
        Why the job stopped early; ``None`` if it ran to the end.
    safe_state_sent, safe_state_acknowledged : bool
        Whether the profile's safe commands were sent at the end (finished or stopped), and
        all answered ``ok``.
    stats : dict
        Counters: ``lines_sent``, ``bytes_sent``, ``resends``, ``resend_requests``, ``timeouts``,
        ``busy``, ``wait``, ``errors``, ``noise``.
    elapsed_s : float [s]
        Time streaming the job (without the stop and safe-state exchange after it).
    temperatures : dict
        The last temperatures the firmware reported, ``'T' -> (current, target)`` [degC].
    start : int
        Index (from 0) of the first job line sent (a resumed job: ``--start-line`` - 1).
    preamble : tuple of str
        What was sent before line ``start`` to restore the machine's state (a resumed job).
    emergency_stop_sent : bool
        Whether ``M112`` was sent (the firmware halts; no safe state can follow it).
    host_actions : tuple of str
        The ``//action:`` requests the printer made (``'cancel'``, ``'pause'``, ...), in order.
    """

    total: int
    executed: int
    uncertain: int | None
    stopped: str | None
    safe_state_sent: bool
    safe_state_acknowledged: bool
    stats: dict
    elapsed_s: float
    temperatures: dict = field(default_factory=dict)
    start: int = 0
    preamble: tuple[str, ...] = ()
    emergency_stop_sent: bool = False
    host_actions: tuple[str, ...] = ()

    @property
    def finished(self) -> bool:
        """Whether every job line from ``start`` on ran."""
        return self.stopped is None and self.start + self.executed == self.total

    @property
    def next_line(self) -> int:
        """Index (from 0) of the first line known not to have run (after any uncertain one)."""
        return self.start + self.executed + (1 if self.uncertain is not None else 0)

    def to_dict(self, job: Sequence[JobLine]) -> dict:
        """A JSON-ready dict, naming lines by job line and file line (both from 1)."""

        def describe(i: int | None):
            if i is None or not 0 <= i < len(job):
                return None
            return {
                "job_line": i + 1,
                "file_line": job[i].source_line,
                "command": job[i].command,
            }

        first, last = self.start, self.start + self.executed - 1
        return {
            "finished": self.finished,
            "stopped": self.stopped,
            "total_lines": self.total,
            "start_line": self.start + 1,
            "executed_lines": self.executed,
            "executed_range": [first + 1, last + 1] if self.executed else None,
            "last_executed": describe(last if self.executed else None),
            "uncertain": describe(self.uncertain),
            "not_executed_from": describe(self.next_line),
            "resume_preamble": list(self.preamble),
            "safe_state": {
                "sent": self.safe_state_sent,
                "acknowledged": self.safe_state_acknowledged,
            },
            "emergency_stop_sent": self.emergency_stop_sent,
            "host_actions": list(self.host_actions),
            "stats": dict(self.stats),
            "elapsed_s": round(self.elapsed_s, 3),
            "lines_per_s": round(self.executed / self.elapsed_s, 1) if self.elapsed_s else None,
            "temperatures": {k: list(v) for k, v in self.temperatures.items()},
        }


class PrinterLink:
    """A connection to a Marlin-style printer.

    Parameters
    ----------
    port : serial.Serial or alike
        An open port with a short read ``timeout`` (see :meth:`open`).
    profile : PrinterProfile
        Its ``safe_commands`` are sent on every stop; its tools' valve commands are used to
        pause.
    ok_timeout : float [s]
        How long to wait for ``ok`` before recovering (plus the time a dwell may take).
    max_retries : int
        Times one line may be sent again (after a timeout, ``wait`` or ``Resend``); one more
        timeout stops the job.
    resend_grace_s : float [s]
        How long to wait for the ``ok`` a firmware may send after ``Resend:``, and for the
        ``Resend:`` after an ``Error:``.
    pause_lift_mm : float [mm]
        How far the head is lifted on pause.
    log : bool
        Keep the conversation in :attr:`conversation`.
    reopen : callable or None
        Returns a fresh open port; used to come back after a disconnect (set by :meth:`open`).
    reconnect_s : float [s]
        After a disconnect, how long to keep trying ``reopen`` so that the safe state can
        still be sent (a USB adapter that drops out and comes back); 0: do not try.
    """

    def __init__(
        self,
        port,
        *,
        profile: PrinterProfile,
        ok_timeout: float = 4.0,
        max_retries: int = 3,
        resend_grace_s: float = 0.1,
        pause_lift_mm: float = 5.0,
        log: bool = False,
        reopen: Callable[[], object] | None = None,
        reconnect_s: float = 0.0,
    ):
        if ok_timeout <= 0:
            raise ValueError(f"ok timeout must be positive seconds, got {ok_timeout}")
        if max_retries < 0:
            raise ValueError(f"max retries must be >= 0, got {max_retries}")
        self.port = port
        self.profile = profile
        self.ok_timeout = float(ok_timeout)
        self.max_retries = int(max_retries)
        self.resend_grace_s = float(resend_grace_s)
        self.pause_lift_mm = float(pause_lift_mm)
        self._reopen = reopen
        self.reconnect_s = float(reconnect_s)
        self.conversation: list[tuple[float, str, str]] | None = [] if log else None
        """``(seconds since start, '>' sent or '<' received, text)`` when ``log`` is on."""
        self.temperatures: dict = {}
        self.resends_safe = profile.firmware.lower() != "klipper"
        """Whether the firmware refuses a line number it already accepted, so that sending a
        line again cannot run it twice (Marlin, RepRapFirmware, Repetier; not Klipper)."""
        self.checksums_required = False
        """Whether the firmware takes only numbered, checksummed lines (found on connecting);
        then the safe state is sent numbered too."""
        self.stats = dict.fromkeys(
            (
                "lines_sent",
                "bytes_sent",
                "resends",
                "resend_requests",
                "stale_refusals",
                "stale_oks",
                "timeouts",
                "busy",
                "wait",
                "errors",
                "noise",
                "reconnects",
                "host_actions",
            ),
            0,
        )
        self.host_actions: list[str] = []
        """The ``//action:`` requests the printer made, in order."""
        self.paused = threading.Event()
        """Set while a pause is in effect (valves closed, head lifted)."""
        self._t0 = time.monotonic()
        self._rx = bytearray()
        self._pushback: deque[Response] = deque()
        self._n = 0
        self._alive = True
        self._halted = False
        self._m112_sent = False
        self._rebooted = False
        self._busy_until = 0.0
        self._resend_has_ok: bool | None = None
        self._stale_refusals = 0  # refusals still owed for copies of an accepted line
        self._probe_owed = 0  # answers to probes that never came (they may still)
        self._stop_reason: str | None = None
        self._after_line_stop: str | None = None
        self._pause = threading.Event()
        self._resume = threading.Event()
        self._emergency = threading.Event()
        self._wlock = threading.Lock()
        self._streaming = False
        self.state = ModalState()
        """The modal state of the lines the firmware accepted (for pause and resume)."""
        self._planned: deque[float] = deque(maxlen=PLANNER_BLOCKS)

    @classmethod
    def open(
        cls,
        url: str,
        *,
        profile: PrinterProfile,
        baud: int = 115200,
        ok_timeout: float = 4.0,
        max_retries: int = 3,
        log: bool = False,
        reconnect_s: float = 3.0,
        resend_grace_s: float = 0.1,
    ) -> PrinterLink:
        """Open ``url`` with pyserial and return an unconnected link (call :meth:`connect`).

        ``url`` is a device (``/dev/ttyUSB0``, ``COM3``, a pseudo-terminal ``/dev/pts/N``) or a
        pyserial URL (``socket://host:port``, ``rfc2217://host:port``, ``loop://``).

        Raises
        ------
        ValueError
            ``baud`` is not positive.
        OSError
            The port cannot be opened (``serial.SerialException`` is an ``OSError``).
        """
        import serial

        if baud <= 0:
            raise ValueError(f"baud rate must be positive, got {baud}")

        def reopen():
            return serial.serial_for_url(url, baudrate=baud, timeout=0.02, write_timeout=5.0)

        return cls(
            reopen(),
            profile=profile,
            ok_timeout=ok_timeout,
            max_retries=max_retries,
            log=log,
            reopen=reopen,
            reconnect_s=reconnect_s,
            resend_grace_s=resend_grace_s,
        )

    # ---- low level -----------------------------------------------------------------------------
    def _note(self, direction: str, text: str) -> None:
        if self.conversation is not None:
            self.conversation.append((round(time.monotonic() - self._t0, 4), direction, text))

    def _write(self, text: str) -> None:
        data = (text + "\n").encode("ascii")
        try:
            with self._wlock:
                self.port.write(data)
        except OSError as exc:  # serial.SerialException is an OSError
            self._alive = False
            raise PrinterDisconnected(f"the port went away while writing: {exc}") from None
        self.stats["bytes_sent"] += len(data)
        self._note(">", text)

    def _send(self, number: int, command: str) -> None:
        self._write(frame(number, command))
        self.stats["lines_sent"] += 1

    def _readline(self, deadline: float) -> Response | None:
        """The next line from the firmware, or ``None`` at ``deadline`` (monotonic seconds).
        Host actions (``//action:``) are acted on here and not returned."""
        if self._pushback:
            return self._pushback.popleft()
        while True:
            i = self._rx.find(b"\n")
            if i >= 0:
                raw = bytes(self._rx[:i])
                del self._rx[: i + 1]
                if not raw.strip():
                    continue
                resp = parse_response(raw)
                self._note("<", resp.text)
                if resp.kind == "other":
                    self.stats["noise"] += 1
                if resp.kind == "action":
                    self._host_action(resp.action)
                    continue
                return resp
            try:
                waiting = self.port.in_waiting
                if time.monotonic() >= deadline:
                    if not waiting:
                        return None
                    chunk = self.port.read(waiting)
                else:
                    chunk = self.port.read(max(1, waiting))
            except OSError as exc:
                self._alive = False
                raise PrinterDisconnected(f"the port went away while reading: {exc}") from None
            self._rx += chunk

    def _host_action(self, action: str) -> None:
        """``//action:cancel`` stops, ``pause``/``paused`` pause, ``resume``/``resumed`` resume;
        other actions (``notification``, ``prompt_...``) are only recorded."""
        self.stats["host_actions"] += 1
        self.host_actions.append(action)
        if action == "cancel":
            self.stop("the printer asked to cancel the job (//action:cancel)")
        elif action in ("pause", "paused") and self._streaming:
            if not self._pause.is_set():
                self.pause()
        elif action in ("resume", "resumed"):
            if self._pause.is_set() or self.paused.is_set():
                self.resume()

    def _absorb_resend_ok(self) -> None:
        """Swallow the ``ok`` a firmware may send right after ``Resend:`` (and learn whether)."""
        if self._resend_has_ok is False:
            return
        end = time.monotonic() + self.resend_grace_s
        held: list[Response] = []
        while True:
            resp = self._readline(end)
            if resp is None:
                if self._resend_has_ok is None:
                    self._resend_has_ok = False
                break
            if resp.kind == "ok":
                self._resend_has_ok = True
                break
            if resp.kind in ("busy", "echo", "other"):
                continue
            held.append(resp)
        self._pushback.extend(held)

    # ---- one line ------------------------------------------------------------------------------
    def _transact(self, n: int, command: str) -> None:
        """Send line ``n`` and return once the firmware has accepted it (its ``ok`` or proof)."""
        allowance = expected_duration_s(command) + self._motion_allowance(command)
        self._send(n, command)
        sent_at = time.monotonic()
        deadline = max(sent_at, self._busy_until) + self.ok_timeout + allowance
        retries = 0
        pending_error: Response | None = None
        error_until = 0.0
        stale = self._stale_refusals  # refusals of copies of the line before, still to come

        def accepted(now: float) -> None:
            self._track(command)
            left = allowance - (now - sent_at)
            self._busy_until = now + left if left > 0 else 0.0
            self._stale_refusals = retries  # each copy sent again may still be refused
            if pending_error is not None:
                self._after_line_stop = f"the printer reported: {pending_error.text}"

        def again(why: str) -> None:
            nonlocal retries, sent_at, deadline
            retries += 1
            if not self.resends_safe:  # a copy could run twice: wait instead
                if retries > self.max_retries:
                    raise PrinterTimeout(
                        f"line {n} ({command}) unanswered after waiting {retries} times "
                        f"{self.ok_timeout + allowance:g} s ({why}); not sent again, as "
                        f"{self.profile.firmware} would run a second copy"
                    )
                deadline = time.monotonic() + self.ok_timeout + allowance
                return
            if retries > self.max_retries:
                self._stale_refusals = retries - 1
                raise PrinterTimeout(
                    f"line {n} ({command}) unanswered after {self.max_retries} retries ({why})"
                )
            self.stats["resends"] += 1
            self._send(n, command)
            sent_at = time.monotonic()
            deadline = sent_at + self.ok_timeout + allowance

        while True:
            if self._emergency.is_set():
                self._emergency_now()
                raise PrinterError("emergency stop (M112) requested")
            now = time.monotonic()
            if pending_error is not None and now > error_until:
                raise PrinterError(f"the printer reported: {pending_error.text}")
            resp = self._readline(min(deadline, now + 0.05))
            now = time.monotonic()
            if resp is None:
                if now >= deadline:
                    self.stats["timeouts"] += 1
                    again(f"no ok within {self.ok_timeout + allowance:g} s")
                continue
            kind = resp.kind
            if kind == "ok":
                if resp.temperatures:
                    self.temperatures = dict(resp.temperatures)
                if resp.line is not None and resp.line < n:
                    continue  # advanced ok naming an older line
                accepted(now)
                return
            if kind == "busy":
                self.stats["busy"] += 1
                deadline = max(deadline, now + self.ok_timeout)
            elif kind == "wait":
                self.stats["wait"] += 1
                if now - sent_at > self.resend_grace_s:
                    again("the printer is idle ('wait')")
            elif kind == "start":
                self._rebooted = True
                raise PrinterRebooted(
                    f"the printer rebooted ('start') while line {n} ({command}) was in flight"
                )
            elif kind == "error":
                self.stats["errors"] += 1
                pending_error, error_until = resp, now + self.resend_grace_s
                if "halted" in resp.text.lower() or "kill" in resp.text.lower():
                    self._halted = True
                    raise PrinterError(f"the printer halted: {resp.text}")
            elif kind == "resend":
                self.stats["resend_requests"] += 1
                err, pending_error = pending_error, None
                r = resp.line
                self._absorb_resend_ok()  # the ok after a refusal answers the refusal
                if r == n + 1:  # the firmware already has line n: its ok was lost
                    accepted(now)
                    return
                if r == n:
                    wording = err is not None and is_line_number_error(err.text)
                    asks = expected_line(err.text) if err is not None else None
                    if (wording and asks == n) or (asks is None and stale > 0):
                        # The refusal of a stale copy of an earlier line (it asks for the line
                        # in flight, which is still coming): not an answer to line n.
                        stale = max(0, stale - 1)
                        self.stats["stale_refusals"] += 1
                        continue
                    again(f"the printer asked for it again: {err.text if err else resp.text}")
                    continue
                if r is not None and r > n + 1:
                    raise PrinterError(
                        f"the printer asked for line {r} while line {n} was in flight: it "
                        f"claims lines the link never sent ({err.text if err else resp.text})"
                    )
                raise PrinterError(
                    f"the printer asked for line {r} while line {n} was in flight; "
                    "refusing to replay lines it already acknowledged"
                )
            elif kind == "temperature":
                self.temperatures = dict(resp.temperatures)

    # ---- session -------------------------------------------------------------------------------
    def connect(self, *, attempts: int = 3) -> None:
        """Reset line numbering (``M110 N0``), waiting out a board that reboots on open.

        A firmware that refuses unnumbered commands (``Error:Missing checksum``) is sent a
        numbered ``M110`` at once, and :attr:`checksums_required` is set.

        Raises
        ------
        PrinterTimeout
            No ``ok`` after ``attempts`` tries (the message quotes what the printer did say).
        """
        heard: Response | None = None
        for _ in range(attempts):
            self._write(frame(0, "M110 N0") if self.checksums_required else "M110 N0")
            deadline = time.monotonic() + self.ok_timeout
            while True:
                resp = self._readline(deadline)
                if resp is None:
                    break
                if resp.kind == "start":
                    time.sleep(0.1)
                    break
                if resp.kind == "error" or (heard is None and resp.kind == "resend"):
                    heard = resp  # an answer, but not the ok asked for
                if resp.kind == "error" and is_checksum_required(resp.text):
                    if not self.checksums_required:
                        self.checksums_required = True
                        self._drain(self.resend_grace_s)
                        self._write(frame(0, "M110 N0"))
                        deadline = time.monotonic() + self.ok_timeout
                    continue
                if resp.kind == "ok":
                    self._n = 0
                    self._drain(self.resend_grace_s)
                    return
        where = getattr(self.port, "port", self.port)
        if heard is not None:
            meaning = ""
            if is_checksum_required(heard.text):
                meaning = (
                    " (it takes only numbered lines with checksums, and refused the numbered "
                    "M110 N0 as well)"
                )
            raise PrinterTimeout(
                f"no ok to M110 N0 on {where} after {attempts} tries of {self.ok_timeout:g} s; "
                f"the printer answered {heard.text!r}{meaning}"
            )
        raise PrinterTimeout(
            f"no answer to M110 N0 on {where} after {attempts} tries of {self.ok_timeout:g} s; "
            "is a Marlin-style printer there at this baud rate?"
        )

    def _drain(self, seconds: float) -> list[Response]:
        end = time.monotonic() + seconds
        out = []
        while (resp := self._readline(end)) is not None:
            out.append(resp)
        return out

    def _next(self) -> int:
        self._n += 1
        return self._n

    def _track(self, command: str) -> None:
        """Follow the modal state and the planner through an accepted line."""
        word = command_word(command)
        feed_before = self.state.feed
        distance = self.state.follow(command, self.profile)
        if word in ("G0", "G1") and distance > 0:
            feed = self.state.feed or feed_before
            feed = feed or min(self.profile.print_feed, self.profile.z_feed)
            self._planned.append(60.0 * distance / feed)
        if word in SYNC_COMMANDS:
            self._planned.clear()

    def _motion_allowance(self, command: str) -> float:
        """Extra time [s] the moves still in the firmware's planner may add before ``ok``."""
        word = command_word(command)
        if word in SYNC_COMMANDS:  # waits for every queued move to finish
            return sum(self._planned)
        if word in ("G0", "G1") and len(self._planned) == PLANNER_BLOCKS:  # waits for a slot
            return max(self._planned)
        return 0.0

    def run(
        self,
        job: Sequence[JobLine],
        *,
        start: int = 0,
        preamble: Sequence[str] = (),
        progress: Callable[[int, int], None] | None = None,
    ) -> JobReport:
        """Stream ``job`` and return what happened; stops safely on any fault (never raises
        :class:`PrinterError`). The safe state is sent at the end, finished or not.

        Parameters
        ----------
        job : sequence of JobLine
            The whole job.
        start : int
            Index (from 0) of the first line to send: resuming a stopped job.
        preamble : sequence of str
            Commands sent (numbered) before line ``start``, e.g. :func:`resume_commands`.
        progress : callable, optional
            ``progress(executed, total)`` after each job line (counting from ``start``).

        Raises
        ------
        ValueError
            ``start`` is outside the job.
        """
        if not 0 <= start <= len(job):
            raise ValueError(f"start line {start + 1} is outside the job (1-{len(job)})")
        t0 = time.monotonic()
        executed = 0
        uncertain: int | None = None
        stopped: str | None = None
        self._streaming = True
        try:
            for command in preamble:
                self._transact(self._next(), command)
            for line in job[start:]:
                if self._stop_reason is not None:
                    stopped = self._stop_reason
                    break
                if self._pause.is_set():
                    self._do_pause()
                    if self._stop_reason is not None:
                        stopped = self._stop_reason
                        break
                uncertain = line.index
                self._transact(self._next(), line.command)
                uncertain = None
                executed += 1
                if progress is not None:
                    progress(executed, len(job) - start)
                if self._after_line_stop is not None:
                    stopped = self._after_line_stop
                    break
        except PrinterError as exc:
            stopped = str(exc)
        except KeyboardInterrupt:
            stopped = "interrupted (Ctrl-C)"
        finally:
            self._streaming = False
        elapsed = time.monotonic() - t0
        if stopped is not None:
            if not self._alive:
                self._reconnect()
            verdict = self._probe(self._n) if uncertain is not None else None
            if verdict is not None:
                executed, uncertain = executed + int(verdict), None
        # Also after a finished job: whatever its end code did, the head is left safe.
        sent, acknowledged = self.send_safe_state()
        return JobReport(
            total=len(job),
            executed=executed,
            uncertain=uncertain,
            stopped=stopped,
            safe_state_sent=sent,
            safe_state_acknowledged=acknowledged,
            stats=dict(self.stats),
            elapsed_s=elapsed,
            temperatures=dict(self.temperatures),
            start=start,
            preamble=tuple(preamble),
            emergency_stop_sent=self._m112_sent,
            host_actions=tuple(self.host_actions),
        )

    def _is_own_m105_answer(self, resp: Response, number: int | None) -> bool:
        """Whether an ``ok`` is the answer to an ``M105`` (it carries temperatures; Marlin's
        ``M105`` reports ``T:`` even without a sensor), or an advanced ok naming its line."""
        if resp.kind != "ok":
            return False
        if resp.temperatures:
            return True
        return number is not None and resp.line is not None and resp.line >= number

    def _probe(self, n: int) -> bool | None:
        """Settle whether line ``n`` ran: send ``N<n+1> M105``, which the firmware accepts only
        if it has line ``n`` (waiting twice the ok-timeout). Only the probe's own answer counts;
        a stale ``ok`` (of line ``n`` itself, or of a refusal) is passed over. ``None``: no
        answer."""
        if not self._alive or self._halted or self._rebooted or not self.resends_safe:
            return None
        stale = self._stale_refusals
        try:
            self._send(n + 1, "M105")
            deadline = time.monotonic() + 2 * self.ok_timeout + self._left_busy()
            while True:
                resp = self._readline(deadline)
                if resp is None:
                    self._probe_owed += 1
                    return None
                if resp.kind == "start":
                    return None
                if resp.kind == "busy":
                    deadline = max(deadline, time.monotonic() + self.ok_timeout)
                elif resp.kind == "ok":
                    if self._is_own_m105_answer(resp, n + 1):
                        self.temperatures = dict(resp.temperatures) or self.temperatures
                        self._n = n + 1
                        return True
                    self.stats["stale_oks"] += 1
                elif resp.kind == "resend":
                    self._absorb_resend_ok()
                    if resp.line == n + 1:  # the firmware has line n
                        self._n = n
                        return True
                    if resp.line == n:
                        if stale > 0:  # the refusal of a copy of line n-1: not the probe's
                            stale -= 1
                            continue
                        self._n = n - 1
                        return False
                    return None
        except PrinterError:
            return None

    def _reconnect(self) -> bool:
        """Try to reopen the port for ``reconnect_s`` seconds; whether it came back."""
        if self._reopen is None or self.reconnect_s <= 0:
            return False
        end = time.monotonic() + self.reconnect_s
        while time.monotonic() < end:
            try:
                port = self._reopen()
            except OSError:
                time.sleep(0.1)
                continue
            self.close()
            self.port, self._alive = port, True
            self._rx.clear()
            self._pushback.clear()
            self.stats["reconnects"] += 1
            self._note("!", "reconnected")
            return True
        return False

    def _left_busy(self) -> float:
        return max(0.0, self._busy_until - time.monotonic())

    def send_safe_state(self) -> tuple[bool, bool]:
        """Send the profile's safe commands (every valve closed, every pressure off), then an
        ``M105`` whose own answer proves the firmware took everything before it.

        They go unnumbered, or numbered (after ``M110``) where the firmware requires checksums;
        refused for want of a checksum, they are sent once more, numbered.

        Returns
        -------
        sent, acknowledged : bool
            Whether they were written, and whether the firmware took them all: the closing
            ``M105`` answered and no command refused on the way.
        """
        if not self._alive or self._halted:
            return False, False
        numbered = self.checksums_required
        commands = list(self.profile.safe_commands)
        if numbered:
            commands = ["M110 N0", *commands]
        refused = learned = False
        needed = self._probe_owed + 1  # M105 answers to come: owed probes', then ours
        seen = 0

        def take(resp: Response) -> None:
            nonlocal refused, seen, learned
            if resp.kind == "ok" and resp.temperatures:
                seen += 1
            elif resp.kind == "error" and not numbered and is_checksum_required(resp.text):
                refused = learned = True
            elif resp.kind == "error" and not (
                not numbered and is_line_number_error(resp.text)  # stale: ours are unnumbered
            ):
                refused = True
            elif resp.kind in ("resend", "start") and numbered:
                refused = True

        try:
            for i, command in enumerate([*commands, "M105"]):
                last = i == len(commands)
                self._write(frame(i, command) if numbered else command)
                deadline = time.monotonic() + self.ok_timeout + self._left_busy()
                while True:
                    resp = self._readline(deadline)
                    if resp is None:
                        break
                    take(resp)
                    if resp.kind == "busy":
                        deadline = max(deadline, time.monotonic() + self.ok_timeout)
                    elif resp.kind == "ok" and (not last or seen >= needed):
                        break
            self._probe_owed = max(0, self._probe_owed - seen)
        except PrinterDisconnected:
            return True, False
        if learned:  # refused for want of a checksum: once more, numbered
            self.checksums_required = True
            self._note("!", "the firmware requires checksums: safe state sent again, numbered")
            return self.send_safe_state()
        if not refused and seen >= needed:
            self.state.open_valves.clear()
            self._n = len(commands) if numbered else self._n
            return True, True
        return True, False

    # ---- control (callable from another thread or a signal handler) ----------------------------
    def stop(self, reason: str = "stopped by the user") -> None:
        """Stop after the line in flight; the safe state is then sent."""
        if self._stop_reason is None:
            self._stop_reason = reason
        self._resume.set()

    def pause(self) -> None:
        """Pause after the line in flight: valves closed, head lifted; :meth:`resume` undoes
        it."""
        self._resume.clear()
        self._pause.set()

    def resume(self) -> None:
        """Resume a pause: head back down, feed rate, positioning mode and valves as they were."""
        self._pause.clear()
        self._resume.set()

    def emergency_stop(self) -> None:
        """Send ``M112`` at once (Marlin's emergency parser acts on it ahead of its queue).

        The firmware halts and refuses every command after, so no safe state can follow: on
        Marlin an ``M42`` valve pin keeps its level; cut the air supply as well.
        """
        self._emergency.set()
        self._resume.set()
        if not self._streaming:
            self._emergency_now()

    def _emergency_now(self) -> None:
        if self._halted or not self._alive:
            return
        self._halted = True
        try:
            if self.checksums_required:
                self._write("\n" + frame(self._n + 1, "M112"))
            else:
                self._write("\nM112")
            self._m112_sent = True
        except PrinterDisconnected:
            pass

    def _do_pause(self) -> None:
        st = self.state
        was_open, relative, feed = set(st.open_valves), st.relative, st.feed
        p = self.profile
        lines: list[str] = []
        for t in sorted(was_open):
            lines += list(p.valve_commands(p.tool(t), opened=False))
        lines += ["G91", f"G1 Z{self.pause_lift_mm:g} F{p.z_feed:g}", "G90"]
        for c in lines:
            self._transact(self._next(), c)
        self.paused.set()
        try:
            while not (self._resume.wait(0.05) or self._emergency.is_set()):
                resp = self._readline(time.monotonic())
                if resp is not None and resp.kind == "start":
                    self._rebooted = True
                    raise PrinterRebooted("the printer rebooted ('start') while paused")
        finally:
            self.paused.clear()
            self._pause.clear()
        if self._emergency.is_set():
            self._emergency_now()
            raise PrinterError("emergency stop (M112) requested while paused")
        if self._stop_reason is not None:
            return
        lines = ["G91", f"G1 Z{-self.pause_lift_mm:g} F{p.z_feed:g}"]
        lines += ["G91" if relative else "G90"]
        if feed is not None:
            lines += [f"G1 F{feed:g}"]
        for t in sorted(was_open):
            lines += list(p.valve_commands(p.tool(t), opened=True))
        for c in lines:
            self._transact(self._next(), c)

    def close(self) -> None:
        """Close the port."""
        try:
            self.port.close()
        except OSError:
            pass
