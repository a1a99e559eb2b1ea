"""TOML recipes: every command-line option of a command, written down once.

``scaffold <command> recipe.toml [flags]`` reads the recipe's keys as that command's options
(the option's long name, ``cell-size`` or ``cell_size``; positional arguments by their name, e.g.
``input``), then the flags on the command line, which override the recipe. Values are what the
option takes: a string or number for a one-value option, a list for a several-value one
(``box = [10, 10, 5]``), ``true``/``false`` for a switch (``keep_islands = true``), a list of
lists for a repeatable one (``term = [[1, 1, 0, 0, 1, 0]]``). Unknown keys, wrong types, counts
or choices are errors that name the key and what it takes (and the valid keys).

The *resolved* recipe -- every option's final value -- is what a report records (key
``recipe``), and :func:`dump_recipe` writes it back as TOML, so ``scaffold <command>
resolved.toml`` reproduces the run exactly.

Example (``scaffold generate graded.toml -o other.stl``)::

    surface = "gyroid"
    porosity = "linear:z:0.6:0.85"
    cell-size = 2.0
    box = [10, 10, 5]
    voxel = 0.08
    output = "graded.stl"
    report = "graded.json"
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

_SKIPPED = (argparse._HelpAction, argparse._VersionAction)


def load_recipe(path: str | os.PathLike) -> dict:
    """Read a TOML recipe; ``ValueError`` (naming the file and the problem) if it cannot be."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"recipe {p}: no such file")
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"recipe {p}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ValueError(f"recipe {p}: cannot be read ({exc.strerror})") from None
    return data


def recipe_actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Recipe key (the option's dest: ``cell_size``) -> argparse action, for every option."""
    return {a.dest: a for a in parser._actions if not isinstance(a, _SKIPPED)}


def _key(name: str) -> str:
    return name.strip().replace("-", "_")


def _describe(action: argparse.Action) -> str:
    if action.nargs == 0:
        return "true or false"
    what = {float: "a number", int: "an integer"}.get(action.type, "a string")
    if action.choices is not None:
        what = "one of " + ", ".join(map(str, action.choices))
    n = action.nargs
    if isinstance(action, argparse._AppendAction):
        inner = f"{n} values" if isinstance(n, int) else "values"
        return f"a list of lists ({inner} each: {what})"
    if isinstance(n, int):
        return f"a list of {n} values ({what})"
    if n in ("+", "*"):
        return f"{what} or a list of them"
    return what


def _scalar(value, action: argparse.Action, key: str, source: str):
    wrong = ValueError(f"recipe {source}: {key} = {value!r}: expected {_describe(action)}")
    if isinstance(value, (bool, dict, list)) or value is None:
        raise wrong
    if isinstance(value, float) and not math.isfinite(value):
        raise wrong
    convert = action.type
    try:
        if convert is None:
            out = str(value)
        elif convert is int:
            if isinstance(value, float) and not value.is_integer():
                raise wrong
            out = int(value)
        elif convert is float:
            out = float(value)
        else:
            out = convert(str(value))
    except (TypeError, ValueError, argparse.ArgumentTypeError):
        raise wrong from None
    if action.choices is not None and out not in action.choices:
        raise ValueError(
            f"recipe {source}: {key} = {value!r} is not one of "
            f"{', '.join(map(str, action.choices))}"
        )
    return out


def _values(value, action: argparse.Action, key: str, source: str, nargs):
    items = value if isinstance(value, list) else [value]
    if not isinstance(value, list) and nargs not in ("+", "*"):
        raise ValueError(f"recipe {source}: {key} = {value!r}: expected {_describe(action)}")
    if isinstance(nargs, int) and len(items) != nargs:
        raise ValueError(
            f"recipe {source}: {key} takes {nargs} values, got {len(items)} ({value!r})"
        )
    if nargs == "+" and not items:
        raise ValueError(f"recipe {source}: {key} takes at least one value, got []")
    return [_scalar(v, action, key, source) for v in items]


def convert_value(value, action: argparse.Action, key: str, source: str):
    """A recipe value as the option's parsed value (what argparse would store)."""
    if action.nargs == 0:  # store_true / store_false / store_const: the dest's value itself
        if not isinstance(value, bool):
            raise ValueError(f"recipe {source}: {key} = {value!r}: expected true or false")
        return value
    if isinstance(action, argparse._AppendAction):
        if not isinstance(value, list) or (
            action.nargs is not None and not all(isinstance(v, list) for v in value)
        ):
            raise ValueError(f"recipe {source}: {key} = {value!r}: expected {_describe(action)}")
        if action.nargs is None:
            return [_scalar(v, action, key, source) for v in value]
        return [_values(v, action, key, source, action.nargs) for v in value]
    if action.nargs in (None, "?"):
        return _scalar(value, action, key, source)
    return _values(value, action, key, source, action.nargs)


def given_on_command_line(parser: argparse.ArgumentParser, argv: list[str]) -> set[str]:
    """Dests of the options named in ``argv`` (exact, ``--opt=value`` or a unique prefix)."""
    strings = parser._option_string_actions
    given = set()
    for token in argv:
        if token == "--":
            break
        if not token.startswith("-") or token == "-" or _is_number(token):
            continue
        name = token.split("=", 1)[0]
        if name in strings:
            given.add(strings[name].dest)
            continue
        if name.startswith("--"):
            matches = {a.dest for s, a in strings.items() if s.startswith(name)}
            if len(matches) == 1:
                given |= matches
        elif len(name) > 2 and name[:2] in strings:  # -o FILE written as -oFILE
            given.add(strings[name[:2]].dest)
    return given


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


@dataclass
class Recipe:
    """A recipe applied to a command's parser.

    Attributes
    ----------
    path : str
        The TOML file.
    values : dict
        Option dest -> parsed value taken from the recipe (after command-line overrides dropped
        what they replace).
    """

    path: str
    values: dict = field(default_factory=dict)

    def record(self, args: argparse.Namespace) -> None:
        """Add the resolved recipe to the command's ``--report`` JSON file, if it wrote one."""
        report = getattr(args, "report", None)
        if not report or not str(report).lower().endswith(".json") or not Path(report).is_file():
            return
        from scaffold.io.files import write_json

        with open(report, encoding="utf-8") as fh:
            data = json.load(fh)
        if isinstance(data, dict) and "recipe" not in data:
            data["recipe"] = resolved_recipe(args, source=self.path)
            write_json(report, data)


def apply_recipe(
    parser: argparse.ArgumentParser, path: str | os.PathLike, argv: list[str]
) -> Recipe:
    """Make a recipe's values the parser's defaults; flags in ``argv`` still override them.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser (its options define the valid keys).
    path : path-like
        The TOML recipe.
    argv : list of str
        The command-line arguments after the recipe (to know what they override).

    Returns
    -------
    Recipe

    Raises
    ------
    ValueError
        Unreadable TOML, an unknown key (the valid ones are listed), a value of the wrong type,
        count or choice, or two keys of options that exclude each other.
    """
    source = str(path)
    data = load_recipe(path)
    actions = recipe_actions(parser)
    values = {}
    for raw, value in data.items():
        key = _key(raw)
        if key not in actions:
            raise ValueError(
                f"recipe {source}: unknown key {raw!r} for this command; valid keys: "
                + ", ".join(sorted(actions))
            )
        if key in values:
            raise ValueError(f"recipe {source}: {raw!r} is given twice")
        values[key] = convert_value(value, actions[key], raw, source)
    given = given_on_command_line(parser, argv)
    for group in parser._mutually_exclusive_groups:
        dests = [a.dest for a in group._group_actions]
        in_recipe = [d for d in dests if d in values]
        if any(d in given for d in dests):  # the command line chose: drop the recipe's pick
            for d in in_recipe:
                values.pop(d)
        elif len(in_recipe) > 1:
            raise ValueError(
                f"recipe {source}: {' and '.join(in_recipe)} exclude each other; give one"
            )
    for key in list(values):
        action = actions[key]
        if key in given and isinstance(action, argparse._AppendAction):
            values.pop(key)  # repeated flags on the command line replace the recipe's list
            continue
        action.required = False
        if not action.option_strings and action.nargs is None:
            action.nargs = "?"  # a positional the recipe supplies may be left out
        action.default = values[key]
    return Recipe(path=source, values=values)


def resolved_recipe(args: argparse.Namespace, *, source: str | None = None) -> dict:
    """The resolved recipe: ``{'source': FILE or None, 'options': {dest: final value}}``."""
    options = {
        k: (str(v) if isinstance(v, os.PathLike) else v)
        for k, v in sorted(vars(args).items())
        if not k.startswith("_")
    }
    return {"source": source, "options": options}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to a TOML recipe")


def dump_recipe(options: dict, *, comment: str = "") -> str:
    """TOML text of ``options`` (dest -> value; ``None`` values are left out: the default)."""
    lines = [f"# {line}" for line in comment.splitlines()]
    for key, value in options.items():
        if value is None:
            continue
        lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"
