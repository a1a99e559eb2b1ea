"""docs/api.md, the Python API reference: current with the docstrings, and its examples run.

Every fenced ``python`` block of ``docs/*.md`` preceded by ``<!-- run: python -->`` is executed,
in a fresh folder holding a link to the package's shipped data (``scaffold/data``), as from a
checkout's root; warnings are shown as a script's user would see them, not raised.
"""

import importlib.util
import re
import warnings
from pathlib import Path

import pytest

import scaffold

DOCS = Path(__file__).resolve().parent.parent / "docs"
RUN = re.compile(r"<!--\s*run:\s*python\s*-->\s*\n```python\n(?P<body>.*?)\n```", re.S)


def _generator():
    spec = importlib.util.spec_from_file_location("api_reference", DOCS / "api_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_api_page_is_current_with_the_docstrings(capsys):
    status = _generator().main(["--check"])
    assert status == 0, "docs/api.md is stale (python docs/api_reference.py):\n" + (
        capsys.readouterr().out
    )


def test_api_page_documents_every_public_name():
    text = (DOCS / "api.md").read_text()
    for name in scaffold.__all__:
        if name != "__version__":
            assert f"### scaffold.{name}\n" in text, name
    assert "**Parameters**" in text and "`device`" in text
    assert "[mm]" in text  # units in the type lines


PAGES = [(p, m["body"]) for p in sorted(DOCS.glob("*.md")) for m in RUN.finditer(p.read_text())]


@pytest.mark.parametrize(("page", "code"), PAGES, ids=[p.stem for p, _ in PAGES])
def test_python_examples_run(page, code, tmp_path, monkeypatch, capsys):
    data = tmp_path / "scaffold" / "data"
    data.parent.mkdir()
    data.symlink_to(Path(scaffold.__file__).parent / "data", target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        exec(compile(code, f"{page.name} example", "exec"), {"__name__": "__main__"})
    out = capsys.readouterr().out
    assert out.strip(), f"{page.name}: the example printed nothing"
    saved = re.findall(r"\.save\(\"([^\"]+)\"\)", code)
    assert saved, f"{page.name}: the example saves nothing"
    for name in saved:  # every file the example saves is there
        assert (tmp_path / name).stat().st_size > 0, f"{page.name}: no {name}"


def test_there_is_a_python_example():
    assert any(p.name == "api.md" for p, _ in PAGES)
