"""The installed package is the source tree: every subpackage is listed for setuptools
(a fresh ``pip install .`` without one could not import it)."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_every_subpackage_is_packaged():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for p in (ROOT / "peelnet").rglob("__init__.py")}
    assert found == listed
