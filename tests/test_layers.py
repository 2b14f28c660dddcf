"""The package's layers (docs/modules.md): a module imports only from its own folder and the
folders below it, and no private name crosses a folder."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "jaxsbw"
# Bottom up; "" is the package's own ground floor (_config, _custom_types, _errors, _files).
FLOORS = ("", "_model", "_engine", "_simulation", "_network", "_fitting", "_report", "_cli")


def _folder(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in FLOORS else ""


def _imports(path: Path, root: Path):
    """`(line, imported module, names)` of every relative import in `path`."""
    module = ".".join(path.relative_to(root.parent).with_suffix("").parts)
    # The package a relative import starts from: the module's own (for __init__.py, itself).
    package = module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            parts = package.split(".")
            base = parts[: len(parts) - (node.level - 1)]
            names = [a.name for a in node.names]
            if node.module:
                yield node.lineno, ".".join(base + [node.module]), names
            else:  # `from . import x`: x is a module of that package
                for name in names:
                    yield node.lineno, ".".join(base + [name]), []


def layer_violations(root: Path = PACKAGE) -> list[str]:
    found = []
    for path in sorted(root.rglob("*.py")):
        if path.parent == root and path.name in ("__init__.py", "__main__.py"):
            continue  # the public surface and the entry point import from every layer
        module = ".".join(path.relative_to(root.parent).with_suffix("").parts)
        here = _folder(module)
        for line, target, names in _imports(path, root):
            there = _folder(target)
            where = f"{path.relative_to(root.parent)}:{line}"
            if FLOORS.index(there) > FLOORS.index(here):
                found.append(f"{where}: {here or 'jaxsbw/'} imports {target}, a layer above it")
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if there != here and private:
                found.append(f"{where}: private {', '.join(private)} of {target} imported across folders")
    return found


def test_every_module_sits_in_a_layer_folder():
    loose = [p.name for p in PACKAGE.glob("*.py")
             if p.name not in ("__init__.py", "__main__.py", "_config.py", "_custom_types.py", "_errors.py",
                               "_files.py")]
    assert not loose, f"modules outside the layer folders (docs/modules.md): {loose}"
    for folder in FLOORS[1:]:
        assert (PACKAGE / folder / "__init__.py").is_file(), folder


def test_no_module_imports_from_a_layer_above_or_a_private_name_across_folders():
    found = layer_violations()
    assert not found, "\n".join(found)


def test_the_check_flags_what_it_should(tmp_path):
    # A check that cannot fail proves nothing: build a tiny package that breaks both rules.
    root = tmp_path / "jaxsbw"
    for folder in ("_model", "_engine"):
        (root / folder).mkdir(parents=True)
        (root / folder / "__init__.py").write_text("")
    (root / "_model" / "params.py").write_text("from .._engine.loop import run\n")
    (root / "_engine" / "loop.py").write_text("from .._model.params import _hidden\n")
    found = layer_violations(root)
    assert any("a layer above it" in f and "params.py" in f for f in found), found
    assert any("private _hidden" in f for f in found), found
