"""The import rule of ARCHITECTURE.md: every import points down the layers, and no module takes another's private names."""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent

ALLOWED = {
    "gacgn.core": {"gacgn.core"},
    "gacgn.nets": {"gacgn.core", "gacgn.nets"},
    "gacgn.data": {"gacgn.core", "gacgn.data"},
    "gacgn.planning": {"gacgn.core", "gacgn.nets", "gacgn.planning"},
    "gacgn.training": {"gacgn.core", "gacgn.nets", "gacgn.planning", "gacgn.data", "gacgn.training"},
    "gacgn_client": {"gacgn_client"},
    "gacgn_server": {"gacgn_client", "gacgn_server", "gacgn", "gacgn.core", "gacgn.nets", "gacgn.planning"},
    "gacgn_sim_eval": {"gacgn_client", "gacgn_sim_eval", "gacgn", "gacgn.core", "gacgn.nets", "gacgn.planning", "gacgn.data", "gacgn_server"},
}
"""Package (layer) -> the layers its modules may import. `gacgn` itself is the re-exported planning API."""
OURS = ("gacgn", "gacgn_client", "gacgn_server", "gacgn_sim_eval")


def _layer(module: str) -> str:
    """The layer of a dotted module name: gacgn.<layer> for the library, else the top package."""
    parts = module.split(".")
    if parts[0] == "gacgn" and len(parts) > 1 and parts[1] in {"core", "nets", "data", "planning", "training"}:
        return ".".join(parts[:2])
    return parts[0] if parts[0] != "gacgn" or len(parts) == 1 else "gacgn." + parts[1]


def _modules() -> list[tuple[str, pathlib.Path]]:
    out = []
    for package, folder in (("gacgn", ROOT / "gacgn"), ("gacgn_client", ROOT / "client" / "gacgn_client"),
                            ("gacgn_server", ROOT / "gacgn_server"), ("gacgn_sim_eval", ROOT / "gacgn_sim_eval")):
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            if "pb" in rel.parts:
                continue  # generated stubs
            name = ".".join((package, *rel.parts)).removesuffix(".__init__")
            out.append((name, path))
    return out


def _imports(path: pathlib.Path) -> list[tuple[str, list[str], int]]:
    """(module, imported names, line) of every import in the file, those inside functions included."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.module, [a.name for a in node.names], node.lineno))
    return found


MODULES = _modules()


def test_the_layers_are_all_there():
    layers = {_layer(name) for name, _ in MODULES}
    assert {"gacgn.core", "gacgn.nets", "gacgn.data", "gacgn.planning", "gacgn.training"} <= layers
    assert all(name != "gacgn" or path.name == "__init__.py" for name, path in MODULES), "no module left outside a layer"


@pytest.mark.parametrize("name,path", MODULES, ids=[name for name, _ in MODULES])
def test_imports_point_down(name, path):
    layer = _layer(name)
    if name == "gacgn":
        return  # the package's __init__ re-exports the planning API
    allowed = ALLOWED[layer]
    bad = []
    for module, names, line in _imports(path):
        if layer == "gacgn_sim_eval" and module.startswith("gacgn_server") and module != "gacgn_server.launch":
            bad.append(f"line {line}: {module} (the benchmark starts the server as a process: gacgn_server.launch only)")
            continue
        if module.split(".")[0] not in OURS or module == "gacgn_client.errors":  # FieldError: the one base of field errors
            continue
        target = _layer(module)
        if target == "gacgn" and names:  # `from gacgn import x`: the re-exported API, or a layer package
            targets = {f"gacgn.{n}" if n in {"core", "nets", "data", "planning", "training"} else "gacgn" for n in names}
        else:
            targets = {target}
        bad += [f"line {line}: {module} ({t})" for t in targets if t not in allowed]
    assert not bad, f"{name} ({layer}) imports upwards or sideways: {bad}"


@pytest.mark.parametrize("name,path", MODULES, ids=[name for name, _ in MODULES])
def test_no_private_names_from_other_modules(name, path):
    bad = [f"line {line}: {module}.{n}" for module, names, line in _imports(path)
           if module.split(".")[0] in OURS and module != name for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, f"{name} takes private names: {bad}"
