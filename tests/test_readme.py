"""Every Python block of the README runs (users copy them first)."""

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def python_blocks():
    text = README.read_text()
    return [m.group(1) for m in re.finditer(r"```python\n(.*?)```", text, flags=re.S)]


def test_readme_has_python_blocks():
    assert len(python_blocks()) >= 1


@pytest.mark.parametrize("k", range(len(python_blocks())))
def test_readme_block_runs(k, tmp_path, monkeypatch):
    """Run block ``k`` on its own (blocks are self-contained) in a scratch folder that
    sees the shipped scenes."""
    (tmp_path / "networks").symlink_to(ROOT / "networks")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    block = python_blocks()[k]
    exec(compile(block, f"README.md python block {k}", "exec"), {"__name__": "__readme__"})  # noqa: S102
    assert os.getcwd() == str(tmp_path)
