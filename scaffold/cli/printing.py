"""``scaffold print`` (module ``printing``: a submodule named ``print`` would shadow the builtin
in ``scaffold.cli``): stream a G-code job to a Marlin-style printer over serial, failing safe.

Ctrl-C stops after the line in flight and sends the profile's safe state (every valve closed,
every pressure off); a second Ctrl-C sends ``M112`` at once. Ctrl-Z (or ``kill -USR1``) pauses
(valves closed, head lifted) and resumes. Whatever stops the job, the terminal says exactly which
lines ran; ``--start-line`` resumes a stopped job from the first line that did not.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

EPILOG = """\
while printing:
  Ctrl-C       stop after the line in flight; the safe state (every valve closed, every
               pressure off) is sent and the report says exactly which lines ran
  Ctrl-C again emergency stop: M112 is sent at once (the firmware halts and takes no safe state
               after it: close the valves and cut the air by hand); the report records it
  Ctrl-Z       pause after the line in flight (valves closed, head lifted); Ctrl-Z again
               resumes (head lowered, valves reopened); kill -USR1 <pid> does the same
  The printer's own Stop/Pause/Resume (//action:cancel, pause, resume) act the same way.

resuming a stopped job:
  scaffold print job.gcode --port ... --start-line N
  N is the report's not_executed_from job_line. Units, positioning, tool, pressures and feed
  are sent again, the head is lifted, moved over the last position, lowered, and the valves
  that were open are reopened before line N.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("file", nargs="?", metavar="FILE.gcode", help="the job (none with --abort)")
    p.add_argument(
        "--port",
        required=True,
        help="serial device (/dev/ttyUSB0, COM3), pseudo-terminal, pyserial URL "
        "(socket://host:port, rfc2217://host:port), or 'virtual' for a dry run against the "
        "built-in virtual printer",
    )
    p.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    p.add_argument(
        "--printer",
        metavar="PROFILE",
        help="printer profile: a built-in name or a .toml file (default: the profile named in "
        "the job's header, else marlin-pneumatic); a job written for another profile is refused",
    )
    p.add_argument(
        "--ok-timeout",
        type=float,
        default=4.0,
        metavar="SECONDS",
        help="wait this long for 'ok' before recovering (longer for dwells, homing, M400); "
        "default 4",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=3,
        help="times one line may be sent again before stopping (default 3)",
    )
    p.add_argument(
        "--reconnect",
        type=float,
        default=3.0,
        metavar="SECONDS",
        help="after a disconnect, keep reopening the port this long to send the safe state "
        "(default 3; 0: do not)",
    )
    p.add_argument("--report", metavar="FILE.json", help="write the job report here")
    p.add_argument(
        "--log", metavar="FILE.json", help="write the conversation with the printer and the report"
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument(
        "--abort",
        action="store_true",
        help="send the safe state (valve closed, pressure off) to the printer and exit",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        metavar="N",
        help="stop safely after N job lines (to rehearse a stop)",
    )
    p.add_argument(
        "--start-line",
        type=int,
        metavar="N",
        help="resume a stopped job from job line N (the report's not_executed_from job_line), "
        "restoring units, positioning, tool, pressures, position (lift and return) and valves",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")


def _open_link(args, profile):
    from scaffold.printer.link import PrinterLink

    if args.port == "virtual":
        from scaffold.printer.virtual import VirtualPrinter

        port = VirtualPrinter(profile, time_scale=0.0).serial()
        return PrinterLink(
            port,
            profile=profile,
            ok_timeout=args.ok_timeout,
            max_retries=args.retries,
            log=bool(args.log),
        )
    return PrinterLink.open(
        args.port,
        profile=profile,
        baud=args.baud,
        ok_timeout=args.ok_timeout,
        max_retries=args.retries,
        log=bool(args.log),
        reconnect_s=args.reconnect,
    )


def _span(job, first: int, last: int) -> str:
    """'job lines a-b (file lines c-d)' for job indices first..last (inclusive)."""
    a, b = job[first], job[last]
    if first == last:
        return f"job line {first + 1} (file line {a.source_line})"
    return f"job lines {first + 1}-{last + 1} (file lines {a.source_line}-{b.source_line})"


def summary(report, job, *, port: str, safe_commands) -> str:
    """What ran and what did not, for the terminal."""
    lines = []
    n, s0 = report.executed, report.start
    if report.finished:
        rate = n / report.elapsed_s if report.elapsed_s else 0.0
        what = f"all {n} job lines" if s0 == 0 else f"job lines {s0 + 1}-{s0 + n} (resumed)"
        lines.append(
            f"done: {what} executed once, in order, in {report.elapsed_s:.1f} s "
            f"({rate:.0f} lines/s) on {port}"
        )
    else:
        lines.append(f"STOPPED: {report.stopped}")
        ran = _span(job, s0, s0 + n - 1) if n else "no job line"
        lines.append("executed:     " + ran + f" of {len(job)}")
        if n:
            lines.append(f"last run:     {job[s0 + n - 1].command}")
        if report.uncertain is not None:
            u = job[report.uncertain]
            lines.append(
                f"uncertain:    {_span(job, u.index, u.index)} '{u.command}' may have run or not"
            )
        rest = report.next_line
        if rest < len(job):
            lines.append(f"not executed: {_span(job, rest, len(job) - 1)}")
            lines.append(f"resume with:  --start-line {rest + 1}")
    if report.emergency_stop_sent:
        lines.append(
            "safe state:   NOT ASSURED: M112 (emergency stop) was sent and the firmware halted; "
            "valve outputs may keep their level: close the valves and cut the air by hand"
        )
    elif report.safe_state_acknowledged:
        lines.append(f"safe state:   sent and acknowledged ({'; '.join(safe_commands)})")
    elif report.safe_state_sent:
        lines.append(
            "safe state:   sent but not all acknowledged; check that every valve is closed "
            "and the pressure off"
        )
    else:
        lines.append(
            "safe state:   NOT SENT (the link is down or the firmware halted): close the "
            "valves and release the pressure by hand"
        )
    st = report.stats
    lines.append(
        f"link:         {st['lines_sent']} lines sent, {st['resends']} resent, "
        f"{st['resend_requests']} resend requests, {st['timeouts']} timeouts, "
        f"{st['errors']} errors, {st['noise']} noise lines, {st['reconnects']} reconnects"
    )
    if report.host_actions:
        lines.append(f"printer asked: {', '.join(report.host_actions)} (//action:)")
    return "\n".join(lines)


class _Controls:
    """Signal handlers: Ctrl-C stops (twice: M112), Ctrl-Z / SIGUSR1 toggle pause."""

    def __init__(self, link, *, quiet: bool):
        self.link, self.quiet, self.saved, self.interrupts = link, quiet, {}, 0

    def _say(self, text: str) -> None:
        if not self.quiet:
            print(f"\nscaffold print: {text}", file=sys.stderr)

    def _interrupt(self, signum, frame) -> None:
        self.interrupts += 1
        if self.interrupts == 1:
            self.link.stop("interrupted (Ctrl-C)")
            self._say("stopping after the line in flight; Ctrl-C again: emergency stop (M112)")
        else:
            self.link.emergency_stop()
            self._say("emergency stop: M112 sent")

    def _toggle(self, signum, frame) -> None:
        if self.link.paused.is_set():
            self.link.resume()
            self._say("resuming")
        else:
            self.link.pause()
            self._say("pausing after the line in flight (valves closed, head lifted)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            handlers = {signal.SIGINT: self._interrupt}
            for name in ("SIGTSTP", "SIGUSR1"):
                if hasattr(signal, name):
                    handlers[getattr(signal, name)] = self._toggle
            for sig, handler in handlers.items():
                self.saved[sig] = signal.signal(sig, handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)


def run(args) -> int:
    from tqdm import tqdm

    from scaffold.cli import CommandError
    from scaffold.cli.common import check_output_paths
    from scaffold.io.files import write_json
    from scaffold.printer.link import ModalState, PrinterError, resume_commands
    from scaffold.printer.profiles import load_profile
    from scaffold.printer.protocol import job_lines

    if args.baud <= 0:
        raise ValueError(f"--baud {args.baud}: the baud rate must be positive")
    if args.ok_timeout <= 0:
        raise ValueError(f"--ok-timeout must be positive seconds, got {args.ok_timeout}")
    if args.reconnect < 0:
        raise ValueError(f"--reconnect must be 0 or more seconds, got {args.reconnect}")
    if args.retries < 0:
        raise ValueError(f"--retries must be 0 or more, got {args.retries}")
    if args.stop_after is not None and args.stop_after < 0:
        raise ValueError(f"--stop-after must be 0 or more lines, got {args.stop_after}")
    if args.start_line is not None and args.abort:
        raise ValueError("--start-line resumes a job; it cannot go with --abort")
    job = []
    start, preamble = 0, []
    if args.abort:
        profile = load_profile(args.printer or "marlin-pneumatic")
    else:
        if args.file is None:
            raise ValueError("give a G-code FILE to print (or --abort to send the safe state)")
        path = Path(args.file)
        if not path.is_file():
            raise ValueError(f"G-code file {path} does not exist")
        try:
            text = path.read_text(encoding="ascii")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path} is not ASCII G-code ({exc})") from None
        job = job_lines(text)
        if not job:
            raise ValueError(f"{path} has no G-code commands (only comments or blank lines)")
        from scaffold.api.functions import job_profile

        profile = job_profile(path, text, args.printer)
        if args.start_line is not None:
            if not 1 <= args.start_line <= len(job):
                raise ValueError(
                    f"--start-line {args.start_line} is outside the job (job lines 1-{len(job)})"
                )
            start = args.start_line - 1
            state = ModalState()
            for line in job[:start]:
                state.follow(line.command, profile)
            try:
                preamble = resume_commands(state, profile)
            except ValueError as exc:
                raise ValueError(f"--start-line {args.start_line}: {exc}") from None
    check_output_paths(args.report, args.log)

    link = _open_link(args, profile)
    try:
        try:
            link.connect()
        except PrinterError as exc:
            raise CommandError(str(exc)) from None
        info = {"port": args.port, "baud": args.baud, "printer": profile.name}
        if args.abort:
            sent, acked = link.send_safe_state()
            out = {**info, "abort": True, "safe_state": {"sent": sent, "acknowledged": acked}}
            if args.report:
                write_json(args.report, out)
            if not args.quiet:
                state = "sent and acknowledged" if acked else "NOT acknowledged"
                print(f"safe state {state}: {'; '.join(profile.safe_commands)}")
            return 0 if acked else 1
        bar = tqdm(
            total=len(job) - start,
            unit="line",
            desc="printing",
            file=sys.stderr,
            disable=args.quiet or not sys.stderr.isatty(),
            leave=False,
        )

        def progress(done: int, total: int) -> None:
            bar.update(done - bar.n)
            if args.stop_after is not None and done >= args.stop_after:
                link.stop(f"--stop-after {args.stop_after}")

        if args.stop_after == 0:
            link.stop("--stop-after 0")
        with _Controls(link, quiet=args.quiet):
            try:
                report = link.run(job, start=start, preamble=preamble, progress=progress)
            finally:
                bar.close()
    finally:
        link.close()

    result = {**info, "file": str(args.file), **report.to_dict(job)}
    if args.report:
        write_json(args.report, result)
    if args.log:
        conversation = [{"t": t, "dir": d, "text": s} for t, d, s in link.conversation or ()]
        write_json(args.log, {**result, "conversation": conversation})
    if args.json:
        print(json.dumps(result, indent=2))
    elif not args.quiet:
        print(summary(report, job, port=args.port, safe_commands=profile.safe_commands))
    return 0 if report.finished else 1
