"""Write docs/api.md, the Python API reference, from the docstrings of ``import scaffold``.

    python docs/api_reference.py          # rewrite docs/api.md
    python docs/api_reference.py --check  # exit 1 (with a diff) if docs/api.md is stale

The page is the guide's front door to scripts and notebooks: an introduction (below, in
``INTRO``), then every name of ``scaffold.__all__`` with its signature and its NumPy-style
docstring as Markdown. ``tests/test_docs_api.py`` checks that the page is current and runs its
Python example.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import inspect
import re
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent / "api.md"

INTRO = """# Python API

Everything the command line does is a function of `import scaffold`, returning a result
object: values, not files (each result's `save(path)` writes one, the format by extension).
The commands are thin layers over these functions, with the same option names and defaults.
Lengths are millimetres, volumes are indexed `[z, y, x]`, porosity is the void fraction
([conventions](conventions.md)).

<!-- run: python -->
```python
import scaffold

s = scaffold.generate(surface="gyroid", kind="network", porosity=0.7, cell_size=2.5,
                      box=(5, 5, 5), grid=48, device="cpu")
print(s.report["porosity_voxel"], s.report["watertight"])
s.save("part.stl")                  # .stl .ply .obj .3mf .glb, or .json for the report
scan = scaffold.load_volume("scaffold/data/shrew/shrew_trabecular_4.1um.tif")
a = scaffold.analyze(scan, thickness=False)           # the voxel size from the file
print(a["bv_tv"], a.porosity_map(0.1).porosity.shape)
p = scaffold.toolpath(scan, nozzle=0.25, layers=2, scale=40)
p.save("part.gcode")
assert p.verify()["ok"]
k = scaffold.mechanics(s, voxel=0.25)                 # voxel finite elements, Ti6Al4V
print(f"E = {k.youngs_modulus_mpa:.0f} MPa")
print(scaffold.stream(p, "virtual")["finished"])      # a dry run on the virtual printer
scaffold.report(s, a, p, k).save("report.html")       # with 3-D views of the part
```

**Devices.** Every function takes `device="cpu" | "cuda" | "cuda:N" | "auto"` (default the
CPU, as on the command line); where a function takes an array, a Warp array's own device is
the default. A script written for the CPU runs on a GPU by changing that one argument
([docs/examples/scan_to_print.py](examples/scan_to_print.py) takes it as `--device`).

**Notebooks.** Results show as a short table with a small figure in Jupyter
(`_repr_html_`), and long computations show a progress bar (tqdm's auto mode: a widget in a
notebook, text on a terminal, nothing when the output is a file). `progress=False` turns it
off; a callable receives each stage instead.

**Names.** `scaffold.mechanics` is also the package `scaffold/mechanics/`: calling it runs
the API function, and its modules stay where they were. The library function of
`Lattice`, `Domain` and `Grid` specs is `scaffold.generation.generate.generate`.

| name | returns | command |
| --- | --- | --- |
| `generate` | `Scaffold`: the mesh and its report | `scaffold generate` |
| `analyze` | `Analysis`: measures, maps, porosity maps | `scaffold analyze` |
| `toolpath` | `PrintProgram`: G-code, the JSON plan | `scaffold toolpath` |
| `mechanics` | `Stiffness`: modulus, stress field | `scaffold mechanics` |
| `stream` | the job report (dict) | `scaffold print` |
| `load_volume` | a `Volume`: grey values and voxel size | |
| `report` | `Report`: one HTML page with 3-D views | (`scaffold run`'s page) |
"""

SECTION = re.compile(r"^(?P<title>[A-Z][A-Za-z ]+)\n-{3,}\n", re.M)
LISTED = ("Parameters", "Returns", "Raises", "Attributes", "Warns", "Yields")


def _items(body: str) -> list[str]:
    """``name : type`` entries (descriptions indented below) as Markdown list items."""
    out, head, text = [], None, []

    def flush():
        if head is not None:
            name, _, kind = head.partition(" : ")
            label = f"`{name.strip()}`" + (f" : *{kind.strip()}*" if kind else "")
            desc = " ".join(t.strip() for t in text if t.strip())
            out.append(f"- {label}" + (f" -- {desc}" if desc else ""))

    for line in body.splitlines():
        if line and not line.startswith(" "):
            flush()
            head, text = line, []
        elif head is not None:
            text.append(line)
    flush()
    return out


def _examples(body: str) -> list[str]:
    code = []
    for line in body.splitlines():
        s = line.strip()
        if s.startswith((">>> ", "... ")):
            code.append(s[4:].replace("  # doctest: +SKIP", "").rstrip())
        elif s and code and not s.startswith(">>>"):
            code.append("# -> " + s)
    return ["```python", *code, "```"] if code else []


ROLE = re.compile(r":(?:class|func|meth|mod|data|attr):`~?([^`]+)`")


def _rst(text: str) -> str:
    """reST inline markup as Markdown: roles to code (last name part), ``x`` to `x`."""
    text = ROLE.sub(lambda m: "`" + m.group(1).split(".")[-1] + "`", text)
    return text.replace("``", "`")


def markdown(doc: str) -> list[str]:
    """A NumPy-style docstring as Markdown lines."""
    parts = SECTION.split(_rst(doc))
    out = [parts[0].strip(), ""]
    for title, body in zip(parts[1::2], parts[2::2], strict=True):
        out.append(f"**{title}**")
        out.append("")
        if title in LISTED:
            out.extend(_items(body.strip("\n")))
        elif title == "Examples":
            out.extend(_examples(body))
        else:
            out.append(body.strip())
        out.append("")
    return out


def _param(p: inspect.Parameter) -> str:
    text = ("*" if p.kind is p.VAR_POSITIONAL else "") + p.name
    if p.annotation is not p.empty:
        text += f": {p.annotation}"
    if p.default is not p.empty:
        text += f" = {p.default!r}" if p.annotation is not p.empty else f"={p.default!r}"
    return text


def _signature(name: str, obj) -> str:
    sig = inspect.signature(obj)
    params = []
    for p in sig.parameters.values():
        if p.kind is p.KEYWORD_ONLY and not any(q in ("*", "*results") or q.startswith("*")
                                                 for q in params):  # fmt: skip
            params.append("*")
        params.append(_param(p))
    ret = "" if sig.return_annotation is inspect.Signature.empty else f" -> {sig.return_annotation}"
    one = f"{name}({', '.join(params)}){ret}"
    if len(one) <= 88:
        return one
    return f"{name}(\n" + "".join(f"    {p},\n" for p in params) + f"){ret}"


def page() -> str:
    sys.path.insert(0, str(PAGE.parent.parent))  # this checkout's package first
    import scaffold

    lines = [INTRO.rstrip(), ""]
    functions = [n for n in scaffold.__all__ if n != "__version__" and not n[0].isupper()]
    classes = [n for n in scaffold.__all__ if n[0].isupper()]
    lines += ["## Functions", ""]
    for name in functions:
        obj = getattr(scaffold, name)
        target = getattr(importlib.import_module("scaffold.api.functions"), name)
        lines += [f"### scaffold.{name}", "", "```python", _signature(name, obj), "```", ""]
        lines += markdown(inspect.getdoc(target))
    lines += ["## Results", ""]
    for name in classes:
        cls = getattr(scaffold, name)
        lines += [f"### scaffold.{name}", ""]
        lines += markdown(inspect.getdoc(cls))
        members = []
        for attr, value in cls.__dict__.items():
            if attr.startswith("_") and attr != "__getitem__":
                continue
            fn = value.fget if isinstance(value, property) else value
            if not callable(fn) or not fn.__doc__:
                continue
            first = _rst(inspect.getdoc(fn).split("\n\n")[0].replace("\n", " "))
            if isinstance(value, property):
                members.append(f"- `.{attr}` -- {first}")
            elif attr == "__getitem__":
                continue
            else:
                sig = _signature(attr, fn).replace("(self, ", "(").replace("(self)", "()")
                members.append(f"- `.{sig}` -- {first}")
        if members:
            lines += ["**Methods and properties**", "", *members, ""]
    text = "\n".join(lines)
    return re.sub(r"\n{3,}", "\n\n", text).rstrip() + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    args = ap.parse_args(argv)
    text = page()
    if args.check:
        old = PAGE.read_text(encoding="utf-8") if PAGE.is_file() else ""
        if old != text:
            diff = difflib.unified_diff(
                old.splitlines(),
                text.splitlines(),
                "docs/api.md",
                "from the docstrings",
                lineterm="",
            )
            print("\n".join(diff))
            print("docs/api.md is stale: run python docs/api_reference.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text, encoding="utf-8")
    print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
