"""``scaffold verify``: re-simulate a G-code program against a printer profile (and its plan).

Exit status 0 when every check passes, 1 when a check fails (each failure listed, one line
each), 2 for bad input (missing file, unknown profile).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("gcode", metavar="FILE.gcode", help="program to check")
    p.add_argument(
        "--printer",
        metavar="PROFILE",
        help="built-in profile name or .toml file (default: the header's 'profile')",
    )
    p.add_argument(
        "--plan",
        metavar="FILE.json",
        help="JSON toolpath from `scaffold toolpath --plan` (enables contour and porosity checks)",
    )
    p.add_argument("--nozzle", type=float, metavar="MM", help="strand diameter (default: plan)")
    p.add_argument(
        "--porosity-tolerance",
        type=float,
        default=0.05,
        help="largest |achieved - target| porosity per region (default 0.05)",
    )
    p.add_argument("--report", metavar="FILE.json", help="write the JSON report here")
    p.add_argument("--json", action="store_true", help="print the JSON report on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="only failures")


def run(args) -> int:
    from scaffold.io.toolpath import read_toolpath_json
    from scaffold.printer.gcode import read_header
    from scaffold.printer.profiles import load_profile
    from scaffold.printer.verify import verify_gcode

    path = Path(args.gcode)
    if not path.is_file():
        raise ValueError(f"G-code file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a text G-code file") from None
    name = args.printer or read_header(text).get("profile")
    if not name:
        raise ValueError(f"{path} has no 'profile' header line: give --printer PROFILE")
    profile = load_profile(name)
    plan = read_toolpath_json(args.plan) if args.plan else None
    if args.report:
        from scaffold.cli.common import check_output_paths

        check_output_paths(args.report)
    report = verify_gcode(
        text,
        profile,
        plan=plan,
        diameter=args.nozzle,
        porosity_tolerance=args.porosity_tolerance,
    )
    report["file"] = str(path)
    if args.report:
        from scaffold.io.files import write_json

        write_json(args.report, report)
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet or not report["ok"]:
        b = report["bounds_mm"]
        bounds = " ".join(
            f"{a.upper()} {v[0]:.2f}..{v[1]:.2f}" for a, v in b.items() if v is not None
        )
        gap = report["min_strand_gap_mm"]
        lines = [
            f"{path.name} on {profile.name}: {report['moves']} moves "
            f"({report['deposition_moves']} depositing), {report['layers']} layers, "
            f"{report['valve_changes']} valve changes, about {report['estimated_time_s'] / 60:.1f}"
            " min",
            f"bounds    {bounds} mm",
            f"strands   min gap {gap:.3f} mm" if gap is not None else "strands   no neighbours",
        ]
        if report["regions"]:
            worst = max(
                abs(r["achieved_porosity"] - r["target_porosity"])
                for r in report["regions"]
                if r["achieved_porosity"] == r["achieved_porosity"]
            )
            lines.append(
                f"porosity  {len(report['regions'])} regions, worst |achieved - target| {worst:.3f}"
            )
        for check, state in report["checks"].items():
            if state != "checked":
                lines.append(f"{check:9s} {state}")
        print("\n".join(lines))
    if report["ok"]:
        if not args.quiet and not args.json:
            print("verify: OK")
        return 0
    errs = report["errors"]
    for e in errs[:20]:
        where = f"line {e['line']}: " if e["line"] else ""
        print(f"scaffold verify: FAIL [{e['kind']}] {where}{e['message']}", file=sys.stderr)
    if len(errs) > 20:
        print(f"scaffold verify: ... and {len(errs) - 20} more", file=sys.stderr)
    print(f"scaffold verify: {path} FAILED {len(errs)} check(s)", file=sys.stderr)
    return 1
