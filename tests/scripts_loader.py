"""Import a file of ``scripts/`` (user tools) or ``dev/`` (contributor checks), not packages, as a module, for the
tests of those files."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"


def load_script(name: str, folder: str = "scripts"):
    """``<folder>/<name>.py`` (``scripts`` or ``dev``) as a module named ``name``."""
    spec = importlib.util.spec_from_file_location(name, ROOT / folder / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
