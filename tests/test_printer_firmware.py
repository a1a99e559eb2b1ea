"""The printer link against firmware behaviour it was not written with: a second, independent
responder (:class:`Firmware`, below) that answers in the documented wordings of Marlin 2.x and
other firmwares, and the built-in virtual printer speaking the same way.

The wordings come from the firmwares' own message tables: Marlin 2.x ``echo:busy: processing`` /
``echo:busy: paused for user`` (host keep-alive), ``Error:Line Number is not Last Line Number+1,
Last Line: N``, ``Error:checksum mismatch, Last Line: N``, ``Error:No Checksum with line number,
Last Line: N``, then ``Resend: N+1`` and ``ok``; Repetier ``Error:expected line X got Y`` and
``Error:Missing checksum`` (its forced-checksum mode, which still takes an unnumbered ``M110``);
host actions ``//action:cancel|pause|resume`` (Marlin), ``// action:...`` (Klipper). What is
checked comes from the responder's own record of what it executed, never from the link's account.

Each test names the defect of issue 18 it covers (1-7, and the per-tool valves).
"""

import json
import queue
import re
import threading
import time
from pathlib import Path

import pytest

from scaffold.cli import main
from scaffold.printer.link import ModalState, PrinterLink, PrinterTimeout, resume_commands
from scaffold.printer.profiles import load_profile, parse_profile
from scaffold.printer.protocol import job_lines
from scaffold.printer.virtual import Fault, VirtualPrinter

PROFILE = load_profile("marlin-pneumatic")
OK_TIMEOUT = 0.2
VALVES = {  # marlin-pneumatic's valve pins, written out by hand: command -> (tool, open)
    "M42 P16 S255": (0, True),
    "M42 P16 S0": (0, False),
    "M42 P17 S255": (1, True),
    "M42 P17 S0": (1, False),
}


class Firmware:
    """A pyserial-like port with a firmware thread behind it, written from the firmwares'
    documented behaviour (not from :mod:`scaffold.printer.virtual`).

    Lines are numbered ``N<n> ...*<xor>``; a line with the wrong number, a bad or missing
    checksum is refused with an ``Error:`` line, ``Resend: last+1`` and (``ok_after_resend``)
    ``ok``. Moves run synchronously at ``move_scale`` times their real duration and ``G4``
    dwells likewise, with ``busy`` printed every ``keepalive`` seconds; ``M0`` waits
    ``user_wait`` seconds printing ``echo:busy: paused for user``. ``M105`` answers ``ok T:..``.

    Hooks, by line number (each fires on the first arrival only): ``say`` lines printed as the
    line arrives (host actions), ``late`` seconds by which its ``ok`` comes late (no keep-alive),
    ``instead`` lines answered instead of executing it.
    """

    def __init__(
        self,
        *,
        busy="echo:busy: processing",
        keepalive=0.05,
        move_scale=0.0,
        user_wait=0.0,
        number_error="Line Number is not Last Line Number+1, Last Line: {last}",
        ok_after_resend=True,
        unnumbered="run",  # 'run', 'refuse' (Error:Missing checksum), 'drop' (silently)
        unnumbered_m110=True,
        line_numbers=True,  # False: numbers and checksums ignored (Klipper)
        say=None,
        late=None,
        instead=None,
        say_later=None,
    ):
        self.busy, self.keepalive, self.move_scale = busy, keepalive, move_scale
        self.user_wait = user_wait
        self.number_error, self.ok_after_resend = number_error, ok_after_resend
        self.unnumbered, self.unnumbered_m110 = unnumbered, unnumbered_m110
        self.line_numbers = line_numbers
        self.say, self.late, self.instead = dict(say or {}), dict(late or {}), dict(instead or {})
        self.say_later = list(say_later or ())  # (seconds after line n arrives, n, text)
        self.last = 0
        self.xy = [0.0, 0.0, 0.0]
        self.feed = 600.0
        self.open = set()
        self.executed = []  # (number or None, command)
        self.received = []
        self.timeout, self.port, self.is_open = 0.01, "firmware", True
        self._out = bytearray()
        self._cv = threading.Condition()
        self._in = queue.Queue()
        self._partial = b""
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        self._emit("start", "echo: External Reset")

    # -- port side
    def write(self, data):
        self._partial += bytes(data)
        *lines, self._partial = self._partial.split(b"\n")
        for raw in lines:
            text = raw.decode("ascii").strip()
            if text:
                self.received.append(text)
                self._in.put(text)
        return len(data)

    @property
    def in_waiting(self):
        with self._cv:
            return len(self._out)

    def read(self, size=1):
        end = time.monotonic() + self.timeout
        with self._cv:
            while not self._out and time.monotonic() < end:
                self._cv.wait(end - time.monotonic())
            out = bytes(self._out[:size])
            del self._out[:size]
            return out

    def close(self):
        self.is_open = False
        self._in.put(None)

    # -- firmware side
    def _emit(self, *lines):
        with self._cv:
            self._out += "".join(f"{s}\n" for s in lines).encode("ascii")
            self._cv.notify_all()

    def _refuse(self, why):
        self._emit(f"Error:{why}", f"Resend: {self.last + 1}")
        if self.ok_after_resend:
            self._emit("ok")

    def _work(self, seconds):
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            time.sleep(min(left, self.keepalive))
            if end - time.monotonic() > 0:
                self._emit(self.busy)

    def job(self):
        """The numbered commands executed, in order."""
        return [c for n, c in self.executed if n is not None]

    def _loop(self):
        while (text := self._in.get()) is not None:
            number, command, checksum = None, text, None
            if "*" in text:
                command, _, given = text.rpartition("*")
                checksum = given
            m = re.match(r"N(-?\d+) ", command)
            payload = command
            if m:
                number, command = int(m.group(1)), command[m.end() :]
            if not self.line_numbers:  # Klipper: the number is skipped, nothing is checked
                self._run(number, command)
                continue
            if number is None:
                if checksum is not None:
                    self._refuse(f"No Line Number with checksum, Last Line: {self.last}")
                    continue
                m110 = command.startswith("M110")
                if self.unnumbered == "refuse" and not (m110 and self.unnumbered_m110):
                    self._emit("Error:Missing checksum")
                    continue
                if self.unnumbered == "drop" and not (m110 and self.unnumbered_m110):
                    continue
                if m110:
                    self.last = int(command.split("N")[-1])
                    self._emit("ok")
                    continue
                self._run(None, command)
                continue
            xor = 0
            for b in payload.encode():
                xor ^= b
            if checksum is None:
                self._refuse(f"No Checksum with line number, Last Line: {self.last}")
                continue
            if int(checksum) != xor:
                self._refuse(f"checksum mismatch, Last Line: {self.last}")
                continue
            if command.startswith("M110"):
                self.last = number
                self._emit("ok")
                continue
            if number != self.last + 1:
                last = self.last
                self._refuse(self.number_error.format(last=last, expected=last + 1, got=number))
                continue
            if number in self.instead:
                self._emit(*self.instead.pop(number))
                continue
            for delay, n, said in list(self.say_later):
                if n == number:
                    self.say_later.remove((delay, n, said))
                    threading.Timer(delay, self._emit, args=(said,)).start()
            if number in self.say:
                self._emit(*self.say.pop(number))
            self.last = number
            self._run(number, command)

    def _run(self, number, command):
        word = command.split()[0]
        w = dict((k, float(v)) for k, v in re.findall(r"([XYZFPS])(-?[\d.]+)", command))
        if command in VALVES:
            tool, opened = VALVES[command]
            (self.open.add if opened else self.open.discard)(tool)
        elif word in ("G0", "G1"):
            self.feed = w.get("F", self.feed)
            to = [w.get(a, p) for a, p in zip("XYZ", self.xy, strict=True)]
            d = sum((a - b) ** 2 for a, b in zip(to, self.xy, strict=True)) ** 0.5
            self.xy = to
            self._work(60.0 * d / self.feed * self.move_scale)
        elif word == "G4":
            self._work((w.get("P", 0.0) / 1000.0 + w.get("S", 0.0)) * self.move_scale)
        elif word == "M0":
            end = time.monotonic() + self.user_wait
            while time.monotonic() < end:
                time.sleep(self.keepalive)
                self._emit("echo:busy: paused for user")
        self.executed.append((number, command))
        if number is not None and number in self.late:
            time.sleep(self.late.pop(number))
        if word == "M105":
            self._emit("ok T:21.3 /0.0 B:21.0 /0.0 @:0 B@:0")
        else:
            self._emit("ok")


def moves(n=10):
    return [f"G1 X{i + 1}.{i:02d} Y{2 * i + 1}.5 F600" for i in range(n)]


def job_with_valve(n=10):
    return job_lines(["G28", "G90", "G1 Z0.4 F300", "M400", "M42 P16 S255", *moves(n), "M400"])


def run_link(port, job, *, profile=PROFILE, control=None, **kw):
    link = PrinterLink(port, profile=profile, ok_timeout=kw.pop("ok_timeout", OK_TIMEOUT), **kw)
    try:
        link.connect()
        report = link.run(job, progress=control(link) if control else None)
    finally:
        link.close()
    return report, link


def numbers_sent(port):
    return [int(m.group(1)) for s in port.received if (m := re.match(r"N(\d+) ", s))]


# ---- 1: a Resend for a line other than n or n+1; every ok matched to its command ---------------


def test_1_resend_for_a_line_ahead_is_not_taken_for_proof_that_the_line_ran():
    # Line 5 is answered by a request for line 7 (ahead: never sent) and the trailing ok.
    # Before: the stop left that ok unread, the probe took it for its own answer, and the
    # report said line 5 ran. It did not: the firmware's record says 4 lines.
    job = job_with_valve()
    fw = Firmware(instead={5: ["Error:Line Number is not Last Line Number+1, Last Line: 6",
                               "Resend: 7", "ok"]})  # fmt: skip
    report, _ = run_link(fw, job)
    assert fw.job() == [j.command for j in job[:4]]  # the probe N6 M105 was refused: no line 5
    assert report.executed == 4 and report.uncertain is None  # the probe: line 5 did not run
    assert "never sent" in report.stopped and "refusing to replay" not in report.stopped
    assert report.safe_state_acknowledged and not fw.open


def test_1_same_on_the_virtual_printer():
    job = job_with_valve()
    printer = VirtualPrinter(PROFILE, faults=[Fault(kind="resend-other", line=5, ask=2)])
    report, _ = run_link(printer.serial(), job)
    assert printer.job_commands() == [j.command for j in job[:4]]
    assert report.executed == 4 and report.uncertain is None
    assert "never sent" in report.stopped
    assert report.safe_state_acknowledged and not printer.valve_open


def test_1_safe_state_is_not_acknowledged_by_stale_oks():
    # Line 7's ok comes 1.5 s late; the link gives up (1 retry of 0.3 s), its probe is not
    # answered in time (0.6 s), and it sends the safe state while the late ok of line 7, the
    # refusal of its copy and the probe's answer are still to come. The firmware silently drops
    # unnumbered commands (Repetier's forced checksums with error echo off), so the valve stays
    # open: the report must not say the safe state was acknowledged. Before, those stale oks
    # were counted as the safe commands' answers.
    job = job_with_valve()
    fw = Firmware(unnumbered="drop", late={7: 1.5})
    report, _ = run_link(fw, job, max_retries=1, ok_timeout=0.3)
    assert report.safe_state_sent and not report.safe_state_acknowledged
    assert fw.open == {0}  # the valve is really still open, as the report warns
    deadline = time.monotonic() + 3.0
    while len(fw.job()) < 8 and time.monotonic() < deadline:  # the late firmware catches up
        time.sleep(0.02)
    assert fw.job() == [j.command for j in job[:7]] + ["M105"]


# ---- 2: Marlin 2.x keep-alive ------------------------------------------------------------------


@pytest.mark.parametrize("busy", ["echo:busy: processing", "busy: processing"])
def test_2_a_long_move_with_marlin2_keepalive_is_not_resent(busy):
    # The G1 X50 Y50 F60 (70 s) at a time scale of 1/60: 1.2 s, keep-alive every
    # 0.05 s, against a 0.2 s ok-timeout. Before: 'echo:busy:' was not understood, the move
    # timed out, was resent, the job stopped and the move that ran was called uncertain.
    job = job_lines(["G90", "G1 X50 Y50 F60", "G1 X0 Y0 F6000", "M400"])
    fw = Firmware(busy=busy, move_scale=1 / 60)
    report, _ = run_link(fw, job)
    assert report.finished and fw.job() == [j.command for j in job]
    assert report.stats["timeouts"] == 0 and report.stats["resends"] == 0
    assert report.stats["busy"] >= 10


def test_2_paused_for_user_keeps_the_line_alive():
    job = job_lines(["G90", "M0", "G1 X1 Y1 F600"])
    fw = Firmware(user_wait=0.8)
    report, _ = run_link(fw, job)
    assert report.finished and report.stats["timeouts"] == 0 and report.stats["busy"] >= 5


def test_2_virtual_printer_speaks_marlin2_keepalive():
    printer = VirtualPrinter(PROFILE, faults=[Fault(kind="busy", line=3, seconds=0.8,
                                                    interval=0.05)])  # fmt: skip
    assert printer.busy_text == "echo:busy: processing"
    report, _ = run_link(printer.serial(), job_with_valve())
    assert report.finished and report.stats["timeouts"] == 0 and report.stats["busy"] >= 5


# ---- 3: duplicate refusals in other wordings -------------------------------------------------

WORDINGS = {
    "marlin": "Line Number is not Last Line Number+1, Last Line: {last}",
    "repetier": "expected line {expected} got {got}",
    "no number": "Line out of sequence",
    "unknown": "refused",
}


@pytest.mark.parametrize("wording", list(WORDINGS))
def test_3_late_ok_then_refused_copy_sends_no_line_twice(wording):
    # Line 7's ok comes 0.45 s late: the link sends it again (same number) after 0.3 s; the
    # firmware refuses that copy in its own wording after the late ok. Before, every later
    # line was sent twice until the end for any wording but Marlin's.
    job = job_with_valve(12)
    fw = Firmware(number_error=WORDINGS[wording], late={7: 0.45})
    report, _ = run_link(fw, job, ok_timeout=0.3)
    assert report.finished and fw.job() == [j.command for j in job]
    sent = numbers_sent(fw)
    again = {n for n in set(sent) if sent.count(n) > 1}
    assert again == {7}  # only the late line was sent again (once per timeout), no other
    assert report.stats["stale_refusals"] >= 1


def test_3_virtual_printer_in_repetier_wording():
    printer = VirtualPrinter(
        PROFILE,
        faults=[Fault(kind="busy", line=7, seconds=0.5, interval=9.0)],
        line_number_error="expected line {expected} got {got}",
        keepalive_s=9.0,
    )
    job = job_with_valve(12)
    report, _ = run_link(printer.serial(), job)
    assert report.finished and printer.job_commands() == [j.command for j in job]
    sent = [int(m.group(1)) for s in printer.received if (m := re.match(r"N(\d+) ", s))]
    assert all(sent.count(n) == 1 for n in set(sent) if n != 7)


def test_3_klipper_runs_duplicates_so_nothing_is_sent_twice():
    # Klipper skips the line number and runs whatever arrives: a copy sent after a late ok
    # would run twice. The link waits instead (the job still finishes, each line once).
    klipper = load_profile("klipper-pneumatic")
    job = job_lines(["G90", *moves(8)])
    fw = Firmware(line_numbers=False, late={4: 0.45})
    report, _ = run_link(fw, job, profile=klipper, ok_timeout=0.3)
    assert report.finished and fw.job() == [j.command for j in job]
    assert report.stats["resends"] == 0 and report.stats["timeouts"] >= 1


def test_3_klipper_line_never_answered_is_left_uncertain_not_probed():
    klipper = load_profile("klipper-pneumatic")
    job = job_lines(["G90", *moves(8)])
    fw = Firmware(line_numbers=False, late={4: 5.0})
    report, _ = run_link(fw, job, profile=klipper, ok_timeout=0.2, max_retries=1)
    assert "not sent again" in report.stopped and report.uncertain == 3
    assert fw.job() == [j.command for j in job[:4]]  # once; no probe ran either


def test_virtual_printer_takes_printcores_handshake():
    # Printrun's printcore resets numbering with 'N-1 M110 N-1*125' and numbers the job from 0,
    # as Marlin allows (M110's own N sets the last line). The virtual printer refused the
    # negative number, so printcore's first line never ran (found streaming with printcore
    # 2.2.0 against it).
    from scaffold.printer.protocol import frame

    printer = VirtualPrinter(PROFILE, time_scale=0.0)
    port = printer.serial()
    try:
        assert frame(-1, "M110 N-1") == "N-1 M110 N-1*125"
        lines = [frame(-1, "M110 N-1"), frame(0, "G28"), frame(1, "G90"), frame(2, "G1 X2 Y2")]
        port.write("".join(f"{line}\n" for line in lines).encode())
        deadline = time.monotonic() + 2.0
        while len(printer.job_commands()) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        port.close()
    assert printer.job_commands() == ["G28", "G90", "G1 X2 Y2"]


# ---- 4: the job's profile ----------------------------------------------------------------------


def header_job(tmp_path, profile_name, valves=None):
    prof = load_profile(profile_name)
    from scaffold.printer.gcode import tool_valves

    head = [f"; profile: {profile_name}", f"; valves: {valves or tool_valves(prof)}"]
    ink = prof.bioink
    body = ["G28", "G90", "G1 Z0.4 F300", ink.select]
    if ink.pressure_set:
        body.append(prof.fill(ink.pressure_set, tool=ink.number, kpa=ink.pressure_kpa))
    body += list(prof.valve_commands(ink, opened=True)) + moves(6)
    body += list(prof.valve_commands(ink, opened=False))
    path = tmp_path / "job.gcode"
    path.write_text("\n".join([*head, "; end of header", *body]) + "\n")
    return path


def test_4_the_profile_comes_from_the_job_header(tmp_path, capsys):
    job, rep = header_job(tmp_path, "cellink-biox"), tmp_path / "r.json"
    assert main(["print", str(job), "--port", "virtual", "--report", str(rep)]) == 0
    report = json.loads(rep.read_text())
    assert report["printer"] == "cellink-biox" and report["finished"]
    assert "M751 T0; M751 T1" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("printer", "valves", "message"),
    [
        ("marlin-pneumatic", None, "was written for printer profile 'cellink-biox'"),
        (None, "T0 M400 | M750 T0 / M400 | M751 T0", "was written with valve commands"),
    ],
)
def test_4_a_job_for_another_printer_is_refused(tmp_path, capsys, printer, valves, message):
    job, rep = header_job(tmp_path, "cellink-biox", valves), tmp_path / "r.json"
    argv = ["print", str(job), "--port", "virtual", "--report", str(rep)]
    assert main(argv + (["--printer", printer] if printer else [])) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and not rep.exists()


# ---- 5: firmware that requires checksums -------------------------------------------------------


def test_5_firmware_refusing_unnumbered_commands_gets_numbered_ones():
    # Every unnumbered line, M110 included, is refused with 'Error:Missing checksum'. Before:
    # 'no answer to M110 N0 ... is a Marlin-style printer there?' after 3 timeouts.
    job = job_with_valve()
    fw = Firmware(unnumbered="refuse", unnumbered_m110=False)
    t0 = time.monotonic()
    report, link = run_link(fw, job)
    assert time.monotonic() - t0 < 3 * OK_TIMEOUT + 2.0
    assert (
        link.checksums_required
        and report.finished
        and fw.job()[: len(job)] == [j.command for j in job]
    )
    assert report.safe_state_acknowledged and not fw.open
    safe = [c for n, c in fw.executed if n is not None][len(job) :]
    assert safe == [*PROFILE.safe_commands, "M105"]  # numbered, and executed


def test_5_safe_state_learns_that_checksums_are_required():
    # Repetier takes an unnumbered M110 in forced-checksum mode, so connecting cannot tell;
    # the first unnumbered safe command is refused, and the safe state is sent again numbered.
    job = job_with_valve()
    fw = Firmware(unnumbered="refuse", unnumbered_m110=True)
    report, link = run_link(fw, job)
    assert report.finished and link.checksums_required
    assert report.safe_state_acknowledged and not fw.open


def test_5_virtual_printer_requiring_checksums():
    printer = VirtualPrinter(PROFILE, require_checksum=True)
    report, link = run_link(printer.serial(), job_with_valve())
    assert link.checksums_required and report.finished and report.safe_state_acknowledged
    assert not printer.valve_open


def test_5_the_error_says_what_the_answer_means():
    class Refusing(Firmware):
        def _loop(self):
            while self._in.get() is not None:
                self._emit("Error:Missing checksum")

    link = PrinterLink(Refusing(), profile=PROFILE, ok_timeout=0.1)
    with pytest.raises(PrinterTimeout, match="answered 'Error:Missing checksum'.*checksums") as exc:
        link.connect(attempts=2)
    assert "is a Marlin-style printer there" not in str(exc.value)


# ---- 6: host action commands -------------------------------------------------------------------


@pytest.mark.parametrize("action", ["//action:cancel", "// action:cancel"])
def test_6_cancel_from_the_printer_stops_safely(action):
    job = job_with_valve(12)
    fw = Firmware(say={9: [action]})
    report, _ = run_link(fw, job)
    assert "//action:cancel" in report.stopped and report.host_actions == ("cancel",)
    ran = fw.job()
    assert ran == [j.command for j in job[: len(ran)]] and 9 <= len(ran) <= 10
    assert report.executed == len(ran) and report.uncertain is None
    assert report.safe_state_acknowledged and not fw.open


def test_6_pause_and_resume_from_the_printer():
    job = job_with_valve(12)
    fw = Firmware(say={8: ["//action:pause"]}, say_later=[(0.4, 8, "//action:resume")])
    paused = []
    report, link = run_link(fw, job, control=lambda link: lambda d, t: paused.append(d))
    assert report.finished and report.host_actions == ("pause", "resume")
    numbered = fw.job()
    k = len(numbered) - len(job)  # what the pause and the resume sent, after job line 8
    assert numbered[:8] + numbered[8 + k :] == [j.command for j in job]
    block = numbered[8 : 8 + k]
    assert "M42 P16 S0" in block and "M42 P16 S255" in block  # valve closed, then reopened
    assert any(c.startswith("G1 Z5") for c in block) and any(c.startswith("G1 Z-5") for c in block)


def test_6_virtual_printer_cancel():
    printer = VirtualPrinter(PROFILE, faults=[Fault(kind="action", line=6, action="cancel")])
    report, _ = run_link(printer.serial(), job_with_valve())
    assert "cancel" in report.stopped and not printer.valve_open
    assert report.executed == len(printer.job_commands())


# ---- 7: resuming a stopped job, M112 in the report, --help, --baud 0 ---------------------------


def test_7_start_line_resumes_and_the_two_runs_execute_every_line_once(tmp_path, capsys):
    path = tmp_path / "job.gcode"
    body = ["G21", "G90", "G28", "T0", "G1 Z0.4 F300", "M400", "M42 P16 S255", *moves(30)]
    body += ["M400", "M42 P16 S0", "T1", "M400", "M42 P17 S255", "G1 X2 Y2 F900", "M400"]
    body += ["M42 P17 S0", "G91", "G1 Z5 F300", "G90"]
    path.write_text("\n".join(body) + "\n")
    job = job_lines(body)
    printer = VirtualPrinter(PROFILE, time_scale=0.0)
    server = printer.serve_pty()
    r1, r2 = tmp_path / "r1.json", tmp_path / "r2.json"
    try:
        argv = ["print", str(path), "--port", server.port, "--ok-timeout", "0.3", "-q"]
        assert main([*argv, "--stop-after", "20", "--report", str(r1)]) == 1
        first = json.loads(r1.read_text())
        resume_at = first["not_executed_from"]["job_line"]
        assert resume_at == 21 and not printer.valve_open  # stopped safely, valve closed
        stopped_at = tuple(printer.position)
        assert main([*argv, "--start-line", str(resume_at), "--report", str(r2)]) == 0
    finally:
        server.close()
    second = json.loads(r2.read_text())
    assert second["finished"] and second["executed_range"] == [21, len(job)]
    preamble = second["resume_preamble"]
    ran = printer.job_commands()
    assert ran[:20] + ran[20 + len(preamble) :] == [j.command for j in job]  # each line once
    assert ran[20 : 20 + len(preamble)] == preamble
    # the modal state before line 21 is what line 20 left: valve open, position, feed
    numbered = [e for e in printer.executed if e.number is not None]
    before, resumed = numbered[19], numbered[19 + len(preamble)]
    assert before.open_tools == resumed.open_tools == frozenset({0})
    assert resumed.position == pytest.approx(before.position) == stopped_at
    assert any(c.startswith("G1 Z") for c in preamble)  # lifted and lowered again


def test_7_resume_commands_restore_the_modal_state():
    state = ModalState()
    lines = ["G21", "G90", "G28", "T1", "M400", "M42 P17 S255", "G1 X3 Y4 Z0.8 F450", "G91"]
    for c in lines:
        state.follow(c, PROFILE)
    out = resume_commands(state, PROFILE, lift_mm=2.0)
    assert out == [
        "G21", "G90", "T1", "G91", "G1 Z2 F300", "G90", "G0 X3.000 Y4.000 F2400",
        "G1 Z0.800 F300", "G1 F450", "M400", "M42 P17 S255", "G4 P100", "G91",
    ]  # fmt: skip
    with pytest.raises(ValueError, match="position.*not known"):
        resume_commands(ModalState(), PROFILE)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--start-line", "0"], "--start-line 0 is outside the job"),
        (["--start-line", "99"], "--start-line 99 is outside the job"),
        (["--start-line", "2"], "--start-line 2: cannot resume: the head position"),
        (["--baud", "0"], "baud rate must be positive"),
    ],
)
def test_7_bad_resume_and_baud(tmp_path, capsys, args, message):
    path = tmp_path / "job.gcode"
    path.write_text("G90\nG1 X1 Y1 F600\nG1 X2 Y2\n")
    rep = tmp_path / "r.json"
    assert main(["print", str(path), "--port", "virtual", "--report", str(rep), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and not rep.exists()


def test_7_help_describes_pause_and_the_emergency_stop(capsys):
    with pytest.raises(SystemExit):
        main(["print", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "Ctrl-Z" in out and "USR1" in out and "M112" in out and "--start-line" in out


def test_7_report_records_m112_and_the_summary_claims_no_safe_state():
    from scaffold.cli.printing import summary

    job = job_lines(["G28", "G90", "M400", "M42 P16 S255", "G4 S3", "G1 X9 Y9 F600"])
    printer = VirtualPrinter(PROFILE)

    def control(link):
        def progress(done, total):
            if done == 4:
                threading.Timer(0.2, link.emergency_stop).start()

        return progress

    report, _ = run_link(printer.serial(), job, control=control)
    assert report.emergency_stop_sent and printer.halted
    assert report.to_dict(job)["emergency_stop_sent"] is True
    text = summary(report, job, port="virtual", safe_commands=PROFILE.safe_commands)
    assert "M112" in text and "acknowledged" not in text


# ---- the second nozzle: per-tool valves --------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["marlin-pneumatic", "cellink-biox", "klipper-pneumatic", "reprap-pneumatic"]
)
def test_builtin_profiles_have_a_valve_per_tool_and_a_safe_state_closing_all(name):
    prof = load_profile(name)
    ink, xl = prof.tools
    assert prof.valve_commands(ink, opened=True) != prof.valve_commands(xl, opened=True)
    safe = set(prof.safe_commands)
    for t in prof.tools:
        assert set(prof.valve_commands(t, opened=False)) - {"M400"} <= safe
        if t.pressure_off:
            assert prof.fill(t.pressure_off, tool=t.number) in safe


def test_a_profile_whose_safe_state_misses_a_valve_is_refused():
    import tomllib

    data = tomllib.loads(Path(PROFILE.source).read_text())
    data["safe"]["commands"] = ["M42 P16 S0"]
    with pytest.raises(ValueError, match="missing for T1: M42 P17 S0"):
        parse_profile(data, "two-valves.toml")


def test_a_stop_with_the_crosslinker_valve_open_closes_it_and_pause_uses_its_own_valve():
    job = job_lines(["G28", "G90", "T1", "M400", "M42 P17 S255", *moves(10)])
    printer = VirtualPrinter(PROFILE)
    seen = {}

    def control(link):
        def later():
            assert link.paused.wait(5.0)
            seen["open"] = set(printer.open_tools)
            link.resume()

        def progress(done, total):
            if done == 7:
                link.pause()
                threading.Thread(target=later, daemon=True).start()
            if done == 12:
                link.stop("user")

        return progress

    report, _ = run_link(printer.serial(), job, control=control)
    assert report.stopped == "user" and seen["open"] == set()
    numbered = printer.job_commands()
    assert numbered.count("M42 P17 S0") == 1 and numbered.count("M42 P17 S255") == 2
    assert "M42 P16 S255" not in numbered  # the bio-ink valve was never touched
    assert report.safe_state_acknowledged and printer.open_tools == set()


def two_tool_program(name):
    from shapely.geometry import Point, box

    from scaffold.printer.gcode import to_gcode
    from scaffold.printer.toolpath import plan_toolpath

    outline = box(20, 20, 30, 26).difference(Point(25, 23).buffer(1.5, quad_segs=4))
    design = plan_toolpath([outline, outline], [(lambda x: 0.6 + 0 * x, lambda y: 0.6 + 0 * y)] * 2,
                           diameter=0.4)  # fmt: skip
    prof = load_profile(name)
    return to_gcode(design, prof), prof


@pytest.mark.parametrize(
    "name", ["marlin-pneumatic", "cellink-biox", "klipper-pneumatic", "reprap-pneumatic"]
)
def test_each_tool_opens_only_its_own_valve_and_the_crosslinker_covers_the_print(name):
    from scaffold.printer.verify import verify_gcode

    text, prof = two_tool_program(name)
    report = verify_gcode(text, prof)
    assert report["ok"], report["errors"]
    assert report["checks"]["crosslink"] == "checked" and report["crosslinker_moves"] > 0
    tool, opened = "T0", {}
    for line in (ln.split(";")[0].strip() for ln in text.splitlines()):
        if re.fullmatch(r"T\d", line):
            tool = line
        what = prof.classify(line) if line else None
        if what is not None and what[0] == "open":
            assert f"T{what[1]}" == tool, f"{line} opens T{what[1]}'s valve while {tool} is on"
            opened[tool] = opened.get(tool, 0) + 1
    assert set(opened) == {"T0", "T1"}


def test_verify_finds_a_layer_the_crosslinker_missed_and_a_valve_opened_for_the_wrong_tool():
    from scaffold.printer.verify import verify_gcode

    text, prof = two_tool_program("marlin-pneumatic")
    lines = text.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("; cross-linker"))
    end = next(i for i in range(first, len(lines)) if lines[i] == "G4 P5000")
    kept = lines[: first + 4] + lines[end:]  # layer 0's passes cut out, its T1 select kept
    report = verify_gcode("\n".join(kept) + "\n", prof)
    assert any(e["kind"] == "crosslink" and "Z0.400" in e["message"] for e in report["errors"])
    wrong = text.replace("T1\n", "", 1)  # the T1 valve then opens while T0 is active
    report = verify_gcode(wrong, prof)
    assert any("T1's valve opened while T0" in e["message"] for e in report["errors"])
