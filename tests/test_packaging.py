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


def test_no_import_cycles_inside_the_package():
    """No module of peelnet imports, at module level or inside a function, a module
    that imports it back (the package's lazy ``__init__`` face excepted)."""
    import ast
    from pathlib import Path

    import networkx as nx

    root = Path(__file__).resolve().parent.parent / "peelnet"
    g = nx.DiGraph()
    for f in root.rglob("*.py"):
        parts = f.relative_to(root.parent).with_suffix("").parts
        mod = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        pkg = mod if f.name == "__init__.py" else mod.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = pkg.split(".")[:len(pkg.split(".")) - (node.level - 1)]
                g.add_edge(mod, ".".join(base + ([node.module] if node.module else [])))
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("peelnet."):
                g.add_edge(mod, node.module)
    assert g.number_of_edges() > 30                      # (the scan sees the imports)
    cycles = [c for c in nx.simple_cycles(g) if "peelnet" not in c]
    assert cycles == []
