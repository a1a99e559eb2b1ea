"""Command-line interface: ``scaffold <command> ...`` (also ``python -m scaffold``).

Commands are a registry, ``COMMANDS``: name -> module. Each module defines
``add_arguments(parser)`` and ``run(args) -> int`` and is imported only when its command runs, so
``scaffold --help`` stays fast. Library errors (``ValueError``, ``TypeError``, ``OSError``) become
one line on stderr and exit status 2; warnings are printed as ``scaffold: warning: ...``.
Any command's options can come from a TOML recipe, ``scaffold CMD recipe.toml [flags]``
(:mod:`scaffold.pipeline.recipes`; the flags override it, the report records the resolved options).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

COMMANDS = {
    "generate": (
        "scaffold.cli.generate",
        "TPMS scaffold -> closed STL/PLY/OBJ/3MF/GLB mesh + JSON report",
    ),
    "demo": ("scaffold.cli.demo", "the whole run on the shipped shrew micro-CT (under a minute)"),
    "mechanics": ("scaffold.cli.mechanics", "voxel FE check: modulus, von Mises stress, E(rho)"),
    "analyze": ("scaffold.cli.analyze", "CT image -> morphometry, texture, profiles, porosity map"),
    "print": ("scaffold.cli.printing", "stream G-code to a printer over serial, failing safe"),
    "bionic": ("scaffold.cli.bionic", "CT scan -> bionic scaffold: TPMS cells in a hex mesh"),
    "toolpath": ("scaffold.cli.toolpath", "CT image -> porosity-driven bi-layer G-code, no STL"),
    "verify": ("scaffold.cli.verify", "re-simulate G-code: bounds, valve, contour, strand gaps"),
    "run": ("scaffold.cli.run", "CT scan -> analysis, graded STL, G-code, HTML report in one go"),
}
"""Command name -> (module, one-line help)."""


class CommandError(Exception):
    """A user error found by a command (printed as one line, exit status 2)."""


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"scaffold: warning: {message}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every registered command (modules imported lazily)."""
    from scaffold import __version__

    parser = argparse.ArgumentParser(
        prog="scaffold",
        description="Porous bone-tissue-engineering scaffolds from CT images to STL and G-code.",
    )
    parser.add_argument("--version", action="version", version=f"warp-scaffold {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, description=help_text)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser.parse_args(argv)  # prints help / version / unknown-command error, and exits
        parser.print_help()
        return 0 if not argv else 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    sub = argparse.ArgumentParser(prog=f"scaffold {name}", description=COMMANDS[name][1])
    module.add_arguments(sub)
    recipe = None
    if len(argv) > 1 and argv[1].lower().endswith(".toml") and not argv[1].startswith("-"):
        from scaffold.pipeline.recipes import apply_recipe  # scaffold CMD recipe.toml [flags]

        try:
            recipe = apply_recipe(sub, argv.pop(1), argv[1:])
        except ValueError as exc:
            print(f"scaffold {name}: error: {exc}", file=sys.stderr)
            return 2
    args = sub.parse_args(argv[1:])
    args._recipe = recipe
    warnings.showwarning = _show_warning
    try:
        status = int(module.run(args) or 0)
        if recipe is not None and status == 0:
            recipe.record(args)  # the resolved recipe goes into the --report JSON
        return status
    except (ValueError, TypeError, OSError, CommandError) as exc:
        print(f"scaffold {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"scaffold {name}: interrupted; no partial output was left", file=sys.stderr)
        return 130
