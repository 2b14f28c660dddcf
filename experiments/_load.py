"""The one loader of experiments/ (a folder of scripts, not a package): a script that uses
another imports it by name, `from _load import sibling; peers = sibling("peers")`. A script
run as `python experiments/<name>.py` has this folder on its path; tests/helpers.py puts it there."""

import importlib.util
from pathlib import Path

HERE = Path(__file__).resolve().parent


def sibling(name: str):
    """`experiments/<name>.py` as a module, loaded fresh (its globals are its own)."""
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
