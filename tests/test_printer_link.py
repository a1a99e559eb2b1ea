"""The printer link against the virtual printer on a real pseudo-terminal, through every fault.

What is checked comes from the virtual firmware's own record (what it executed, in what order,
and its valve state), not from the link's account: each job line executed exactly once and in
order, or the job stopped safely with the valve closed and no line replayed.
"""

import functools
import operator
import threading
import time

import pytest

from scaffold.printer.link import PrinterLink
from scaffold.printer.profiles import load_profile
from scaffold.printer.protocol import (
    checksum,
    expected_duration_s,
    frame,
    job_lines,
    parse_response,
    unframe,
)
from scaffold.printer.virtual import Fault, VirtualPrinter

PROFILE = load_profile("marlin-pneumatic")
OK_TIMEOUT = 0.25  # short for speed, long enough for a loaded 2-core machine


def make_job(n_moves=12, *, extra=()):
    """A job whose lines are all different, with the valve open over the moves."""
    lines = ["G28", "G90", "G1 Z0.4 F300", "M400", "M42 P16 S255"]
    lines += [f"G1 X{i + 1}.{i:02d} Y{2 * i + 1}.5 F600" for i in range(n_moves)]
    lines += list(extra) + ["M400", "M42 P16 S0", "G1 Z5 F300"]
    return job_lines(lines)


def stream(job, *, faults=(), printer_kw=None, link_kw=None, profile=PROFILE, control=None):
    """Run ``job`` over a pty; returns (report, printer)."""
    printer = VirtualPrinter(profile, faults=faults, **(printer_kw or {}))
    server = printer.serve_pty()
    try:
        link = PrinterLink.open(
            server.port,
            profile=profile,
            baud=115200,
            ok_timeout=(link_kw or {}).pop("ok_timeout", OK_TIMEOUT),
            reconnect_s=(link_kw or {}).pop("reconnect_s", 0.0),
            **(link_kw or {}),
        )
        try:
            link.connect()
            report = link.run(job, progress=control(link, printer) if control else None)
        finally:
            link.close()
        time.sleep(0.05)  # let the firmware finish what it has
    finally:
        server.close()
    return report, printer


def commands(job):
    return [j.command for j in job]


# ---- protocol ---------------------------------------------------------------------------------


def test_checksum_matches_published_example_and_xor():
    # RepRap wiki, "G-code: checksum": "N3 T0*57".
    assert frame(3, "T0") == "N3 T0*57"
    payload = "N123 G1 X10.5 Y-3 F600"
    assert checksum(payload) == functools.reduce(operator.xor, payload.encode())
    fr = unframe(frame(7, "G1 X1"))
    assert (fr.number, fr.command, fr.checksum_ok) == (7, "G1 X1", True)
    assert unframe("N7 G1 X1*0").checksum_ok is False


def test_job_lines_strip_comments_and_refuse_numbered_lines():
    job = job_lines("G28 ; home\n\n(a comment)\n  G1 X1 (inline) Y2 ;x\n")
    assert [(j.index, j.source_line, j.command) for j in job] == [
        (0, 1, "G28"),
        (1, 4, "G1 X1  Y2"),
    ]
    with pytest.raises(ValueError, match="line 2.*line number or checksum"):
        job_lines("G28\nN5 G1 X1*33\n")


@pytest.mark.parametrize(
    ("text", "kind", "line"),
    [
        ("ok", "ok", None),
        ("ok N12 P15 B3", "ok", 12),
        ("Resend: 5", "resend", 5),
        ("rs N7", "resend", 7),
        ("Error:checksum mismatch, Last Line: 4", "error", 4),
        ("busy: processing", "busy", None),
        ("echo:busy: processing", "busy", None),  # Marlin 2.x
        ("echo:busy: paused for user", "busy", None),
        ("//action:cancel", "action", None),
        ("// action:pause", "action", None),  # Klipper
        ("Error:expected line 5 got 4", "error", None),  # Repetier
        ("wait", "wait", None),
        ("start", "start", None),
        ("echo:Unknown command", "echo", None),
        ("\ufffd\ufffd", "other", None),
    ],
)
def test_parse_response(text, kind, line):
    r = parse_response(text)
    assert (r.kind, r.line) == (kind, line)


def test_parse_temperatures_and_dwell_allowances():
    r = parse_response("ok T:201.5 /210.0 B:60.0 /60.0 @:0 B@:0")
    assert r.kind == "ok" and r.temperatures == {"T": (201.5, 210.0), "B": (60.0, 60.0)}
    assert expected_duration_s("G4 S30") == 30.0
    assert expected_duration_s("G4 P1500") == 1.5
    assert expected_duration_s("G28") > 30 and expected_duration_s("M400") == 0.0
    assert expected_duration_s("G1 X1") == 0.0


# ---- faults that the link recovers from: every line once, in order ----------------------------

RECOVERABLE = {
    "clean": ([], {}),
    "corrupted line": ([Fault(kind="corrupt-line", line=7)], {}),
    "lost ok": ([Fault(kind="lost-ok", line=7)], {}),
    "lost ok, advanced ok": ([Fault(kind="lost-ok", line=7)], {"advanced_ok": True}),
    "lost line": ([Fault(kind="lost-line", line=7)], {}),
    "duplicate line": ([Fault(kind="duplicate-line", line=7)], {}),
    "resend with ok": ([Fault(kind="resend", line=7, ok=True)], {}),
    "resend without ok": (
        [Fault(kind="resend", line=7, ok=False), Fault(kind="corrupt-line", line=9)],
        {"ok_after_resend": False},
    ),
    "busy": ([Fault(kind="busy", line=7, seconds=0.6, interval=0.05)], {}),
    "slow without keep-alive": ([Fault(kind="busy", line=7, seconds=0.5, interval=9.0)], {}),
    "wait": ([Fault(kind="wait", line=7, interval=0.05)], {}),
    "garbage bytes": ([Fault(kind="garbage", line=3), Fault(kind="garbage", line=8)], {}),
    "many at once": (
        [
            Fault(kind="lost-ok", line=3),
            Fault(kind="corrupt-line", line=4),
            Fault(kind="duplicate-line", line=6),
            Fault(kind="lost-line", line=8),
            Fault(kind="garbage", line=9),
            Fault(kind="lost-ok", line=10),
            Fault(kind="lost-ok", line=11),
        ],
        {},
    ),
}


@pytest.mark.parametrize("name", list(RECOVERABLE))
def test_every_line_executed_once_in_order(name):
    faults, printer_kw = RECOVERABLE[name]
    job = make_job()
    report, printer = stream(job, faults=faults, printer_kw=printer_kw)
    assert report.finished, report.stopped
    assert printer.job_commands() == commands(job)  # once each, in order
    assert report.executed == len(job)
    assert report.safe_state_acknowledged and not printer.valve_open


def test_busy_keeps_the_line_alive_without_timeouts():
    report, printer = stream(
        make_job(), faults=[Fault(kind="busy", line=7, seconds=0.6, interval=0.05)]
    )
    assert report.finished and report.stats["busy"] >= 5
    assert report.stats["timeouts"] == 0 and report.stats["resends"] == 0


def test_resend_without_ok_costs_no_timeout():
    report, printer = stream(
        make_job(),
        faults=[Fault(kind="corrupt-line", line=7)],
        printer_kw={"ok_after_resend": False},
    )
    assert printer.job_commands() == commands(make_job())
    assert report.stats["timeouts"] == 0 and report.stats["resends"] == 1


def test_ok_before_long_dwell_is_not_a_lost_ok():
    # The firmware acknowledges a 0.5 s dwell at once and then dwells: the next line's ok takes
    # longer than the ok-timeout, which the link must allow for instead of resending.
    job = make_job(extra=["G4 P500", "G1 X0 Y0 F600"])
    dwell = next(j.index for j in job if j.command == "G4 P500") + 1
    report, printer = stream(
        job,
        faults=[Fault(kind="early-ok", line=dwell)],
        printer_kw={"keepalive_s": 9.0},
    )
    assert report.finished
    assert printer.job_commands() == commands(job)
    assert report.stats["timeouts"] == 0 and report.stats["resends"] == 0


def test_long_dwell_gets_a_longer_timeout():
    job = make_job(extra=["G4 P400"])
    report, printer = stream(job, printer_kw={"keepalive_s": 9.0})
    assert report.finished and report.stats["timeouts"] == 0
    assert printer.job_commands() == commands(job)


@pytest.mark.parametrize("estimate", [True, False])
def test_queued_moves_extend_the_wait_of_m400(estimate, monkeypatch):
    # 20 moves of ~30 mm at 600 mm/min (3 s each), run at motion scale 0.02 (0.06 s each), no
    # keep-alive: M400 waits for the planner's 16 queued moves (~1 s), longer than the 0.25 s
    # ok-timeout. The link allows for the moves it sent; without that estimate (the control
    # case) the same run times out and resends.
    if not estimate:
        monkeypatch.setattr(PrinterLink, "_motion_allowance", lambda self, command: 0.0)
    moves = [f"G1 X{30 * (i % 2) + 10} Y{i}.{i:02d} F600" for i in range(20)]
    job = job_lines(["G90", *moves, "M400", "M42 P16 S0"])
    report, printer = stream(job, printer_kw={"motion_scale": 0.02, "keepalive_s": 9.0})
    assert report.finished and printer.job_commands() == commands(job)
    if estimate:
        assert report.stats["timeouts"] == 0 and report.stats["resends"] == 0
    else:
        assert report.stats["timeouts"] >= 1  # the test can tell


# ---- faults where continuing is wrong: stop safely --------------------------------------------


def test_reboot_stops_without_replay_and_closes_the_valve():
    job = make_job()
    report, printer = stream(job, faults=[Fault(kind="reboot", line=9)])
    assert not report.finished and "rebooted" in report.stopped
    before = printer.job_commands(boot=0)
    assert before == commands(job)[: len(before)] and len(before) == 8
    assert printer.job_commands(boot=1) == []  # nothing replayed after the reboot
    assert report.executed == 8 and report.uncertain == 8
    after = [e.command for e in printer.executed if e.boot == 1]
    # only the safe state was sent, and the M105 whose answer proves it was taken
    assert after == [*PROFILE.safe_commands, "M105"]
    assert report.safe_state_sent and report.safe_state_acknowledged
    assert not printer.valve_open


def test_disconnect_reports_exactly_what_ran():
    job = make_job()
    report, printer = stream(job, faults=[Fault(kind="disconnect", line=9)])
    assert not report.finished and "went away" in report.stopped
    ran = printer.job_commands()
    assert ran == commands(job)[:8]
    assert report.executed == 8 and report.uncertain == 8
    # The link is down: no safe state could be sent, and the report says so. The firmware kept
    # its valve open (as a real one would) -- which is why the user is told.
    assert not report.safe_state_sent
    assert printer.valve_open


def test_disconnect_then_port_comes_back_gets_the_valve_closed(tmp_path):
    # The adapter drops out as line 9 arrives and is back 0.3 s later under the same name; the
    # firmware kept running with the valve open. The link reopens the port, settles line 9 with
    # the probe (it never arrived) and sends the safe state.
    job = make_job()
    printer = VirtualPrinter(PROFILE, faults=[Fault(kind="disconnect", line=9, reappear_s=0.3)])
    server = printer.serve_pty(link=tmp_path / "ttyPRINTER")
    try:
        link = PrinterLink.open(
            server.port, profile=PROFILE, ok_timeout=OK_TIMEOUT, reconnect_s=2.0
        )
        try:
            link.connect()
            report = link.run(job)
        finally:
            link.close()
    finally:
        server.close()
    assert "went away" in report.stopped and report.stats["reconnects"] == 1
    assert printer.job_commands()[:8] == commands(job)[:8]
    assert report.executed == 8 and report.uncertain is None  # the probe: line 9 did not run
    assert report.safe_state_acknowledged and not printer.valve_open


def test_unanswered_line_stops_after_retries_and_the_probe_settles_it():
    # Line 9 takes 0.9 s with no keep-alive: the link gives up after 2 retries of 0.25 s, then
    # asks (numbered M105) whether line 9 ran, and sends the safe state.
    job = make_job()
    report, printer = stream(
        job,
        faults=[Fault(kind="busy", line=9, seconds=0.9, interval=9.0)],
        link_kw={"max_retries": 2},
    )
    assert not report.finished and "unanswered" in report.stopped
    assert printer.job_commands()[:9] == commands(job)[:9]
    assert printer.job_commands()[9:] == ["M105"]  # the probe, nothing else numbered
    assert report.executed == 9 and report.uncertain is None  # the probe found it ran
    assert report.safe_state_acknowledged and not printer.valve_open


def test_hung_printer_leaves_the_line_uncertain():
    job = make_job()
    report, printer = stream(
        job,
        faults=[Fault(kind="busy", line=9, seconds=30.0, interval=99.0)],
        link_kw={"max_retries": 1},
    )
    assert "unanswered" in report.stopped
    assert report.executed == 8 and report.uncertain == 8
    assert report.safe_state_sent and not report.safe_state_acknowledged
    assert printer.job_commands() == commands(job)[:9]


def test_error_without_resend_stops_the_job():
    job = make_job()
    report, printer = stream(job, faults=[Fault(kind="error", line=9)])
    assert "reported" in report.stopped
    assert printer.job_commands() == commands(job)[:9]
    assert report.executed == 9 and report.safe_state_acknowledged
    assert not printer.valve_open


def test_stop_request_stops_after_the_line_in_flight():
    job = make_job()

    def control(link, printer):
        def progress(done, total):
            if done == 10:
                link.stop("--abort")

        return progress

    report, printer = stream(job, control=control)
    assert report.stopped == "--abort" and report.executed == 10 and report.uncertain is None
    assert printer.job_commands() == commands(job)[:10]
    tail = [e.command for e in printer.executed[-len(PROFILE.safe_commands) - 1 :]]
    assert tail == [*PROFILE.safe_commands, "M105"]
    assert not printer.valve_open


def test_pause_resume_restores_position_and_valve():
    job = make_job()
    seen = {}

    def control(link, printer):
        def resume_later():
            assert link.paused.wait(5.0)
            seen["valve"] = printer.valve_open
            seen["position"] = tuple(printer.position)
            link.resume()

        def progress(done, total):
            if done == 8:
                link.pause()
                threading.Thread(target=resume_later, daemon=True).start()

        return progress

    report, printer = stream(job, control=control)
    assert report.finished
    numbered = [e for e in printer.executed if e.number is not None]
    rest = len(job) - 8
    assert [e.command for e in numbered[:8]] == commands(job)[:8]
    assert [e.command for e in numbered[-rest:]] == commands(job)[8:]
    block = [e.command for e in numbered[8:-rest]]  # what the pause and resume sent
    assert block and not any(c.startswith("G1 X") for c in block)
    before, resumed = numbered[7], numbered[-rest - 1]
    assert before.valve_open and before.position == (3.02, 5.5, 0.4)  # job line 8: G1 X3.02 Y5.5
    assert seen["valve"] is False
    assert seen["position"] == pytest.approx((3.02, 5.5, 5.4))  # lifted 5 mm, valve closed
    assert resumed.valve_open and resumed.position == pytest.approx(before.position)


def test_emergency_stop_bypasses_the_queue():
    job = make_job(extra=["G4 S3", "G1 X99 Y99 F600"])

    def control(link, printer):
        def progress(done, total):
            if job[done - 1].command == "M42 P16 S255":
                threading.Timer(0.3, link.emergency_stop).start()

        return progress

    t0 = time.monotonic()
    report, printer = stream(job, control=control)
    assert time.monotonic() - t0 < 2.5  # the 3 s dwell was cut short
    assert printer.halted and "M112" in report.stopped
    assert "G1 X99 Y99 F600" not in printer.job_commands()
    assert not report.safe_state_sent  # a halted Marlin refuses it; the report says so


@pytest.mark.parametrize("profile", ["cellink-biox", "klipper-pneumatic", "reprap-pneumatic"])
def test_other_profiles_stop_with_valve_closed_and_pressure_off(profile):
    prof = load_profile(profile)
    tool = 0
    opening = [prof.fill(c, tool=tool) for c in prof.valve_open]
    pressure = [prof.fill(prof.pressure_set, tool=tool, kpa=80.0)]
    job = job_lines(["G28", "G90", *pressure, *opening] + [f"G1 X{i}.25 Y1 F600" for i in range(8)])
    # Klipper never refuses a duplicate, so a lost ok is not recovered there by sending the line
    # again (see test_printer_firmware); a slow line with keep-alive is, everywhere.
    fault = (
        Fault(kind="busy", line=7, seconds=0.4, interval=0.05)
        if prof.firmware == "klipper"
        else Fault(kind="lost-ok", line=7)
    )
    report, printer = stream(job, faults=[fault], profile=prof)
    assert report.finished and printer.job_commands() == commands(job)
    last = [e for e in printer.executed if e.number is not None][-1]
    assert last.valve_open and last.pressure_kpa == pytest.approx(80.0, abs=0.6)  # 3 decimals
    assert report.safe_state_acknowledged  # also sent after a finished job
    assert not printer.valve_open and printer.pressure_kpa == 0.0

    def control(link, printer):
        def progress(done, total):
            if done == len(job) - 2:
                link.stop("user")

        return progress

    report, printer = stream(job, profile=prof, control=control)
    assert report.stopped == "user" and report.safe_state_acknowledged
    assert not printer.valve_open and printer.pressure_kpa == 0.0


def test_in_process_port_recovers_too():
    # ``--port virtual`` uses the in-process port; the same faults, the same guarantee.
    job = make_job()
    printer = VirtualPrinter(
        PROFILE, faults=[Fault(kind="lost-ok", line=4), Fault(kind="corrupt-line", line=6)]
    )
    link = PrinterLink(printer.serial(), profile=PROFILE, ok_timeout=OK_TIMEOUT)
    try:
        link.connect()
        report = link.run(job)
    finally:
        link.close()
    assert report.finished and printer.job_commands() == commands(job)


def test_emergency_stop_while_paused():
    job = make_job()

    def control(link, printer):
        def progress(done, total):
            if done == 8:
                link.pause()
                threading.Thread(
                    target=lambda: link.paused.wait(5.0) and link.emergency_stop(), daemon=True
                ).start()

        return progress

    report, printer = stream(job, control=control)
    assert "M112" in report.stopped and printer.halted
    assert printer.job_commands()[:8] == commands(job)[:8]
    moves_after = [c for c in commands(job)[8:] if c.startswith("G1 X")]
    assert moves_after and not set(moves_after) & set(printer.job_commands())
    assert not printer.valve_open  # the pause had closed it before the halt


def test_pyserial_socket_url(tmp_path):
    # The same link through pyserial's socket:// handler: the virtual printer behind a TCP port.
    import socket

    job = make_job()
    printer = VirtualPrinter(PROFILE, faults=[Fault(kind="lost-ok", line=6)])
    listener = socket.create_server(("127.0.0.1", 0))
    host, port = listener.getsockname()

    def serve():
        conn, _ = listener.accept()
        printer.attach(conn.sendall, lambda reappear_s=None: conn.close())
        printer.start()
        with conn:
            while data := conn.recv(4096):
                printer.receive(data)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    link = PrinterLink.open(f"socket://{host}:{port}", profile=PROFILE, ok_timeout=OK_TIMEOUT)
    try:
        link.connect()
        report = link.run(job)
    finally:
        link.close()
        printer.stop()
        thread.join(2.0)
        listener.close()
    assert report.finished and printer.job_commands() == commands(job)
    assert report.safe_state_acknowledged and not printer.valve_open


class ScriptedPort:
    """A port whose firmware answers ``ok`` (``M105``: with temperatures, as Marlin does) except
    where a line number has a scripted answer."""

    def __init__(self, answers):
        self.answers, self.sent, self.buf, self.timeout, self.port = answers, [], b"", 0.01, "x"

    def write(self, data):
        text = data.decode().strip()
        self.sent.append(text)
        number = unframe(text).number if text.startswith("N") else None
        plain = b"ok T:25.0 /0.0\n" if "M105" in text else b"ok\n"
        self.buf += self.answers.pop(number, plain)
        return len(data)

    @property
    def in_waiting(self):
        return len(self.buf)

    def read(self, size=1):
        if not self.buf:
            time.sleep(self.timeout)
        out, self.buf = self.buf[:size], self.buf[size:]
        return out

    def close(self):
        pass


def test_request_for_an_acknowledged_line_is_refused_not_replayed():
    job = make_job()
    port = ScriptedPort({4: b"Error:something odd, Last Line: 0\nResend: 1\nok\n"})
    link = PrinterLink(port, profile=PROFILE, ok_timeout=OK_TIMEOUT)
    link.connect()
    report = link.run(job)
    assert "refusing to replay" in report.stopped
    numbered = [unframe(s).number for s in port.sent if s.startswith("N")]
    assert numbered[:4] == [1, 2, 3, 4] and numbered.count(1) == 1  # nothing sent again
    assert port.sent[5] == "N5 M105*34"  # the probe after the stop: accepted, so line 4 ran
    assert report.executed == 4 and report.uncertain is None
    assert port.sent[-3:] == [*PROFILE.safe_commands, "M105"]


def test_line_number_errors_are_told_from_damaged_lines():
    from scaffold.printer.protocol import is_line_number_error

    assert is_line_number_error("Error:Line Number is not Last Line Number+1, Last Line: 3")
    assert not is_line_number_error("Error:checksum mismatch, Last Line: 3")
    with pytest.raises(ValueError, match="checksum"):
        unframe("N3 G1 X1*xx")
