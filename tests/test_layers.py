"""The floors of the code: every import, at the top of a module or inside a function,
points downward only (physics < runtime < bridges < tools < cli), and the data folders
hold no code beyond a thin ``__init__``."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FLOORS = [
    ("sitl.physics", 0),
    ("sitl.runtime", 1),
    ("bridge", 2),
    ("sitl.tools", 3),
    ("sitl.cli", 4),
]
"""(package prefix, floor): a module may import its own floor and those below."""

DATA = ("vehicles", "scenery")
"""Data folders: anyone may import them (their ``FOLDER``); they import nothing of ours."""


def floor_of(module):
    for prefix, floor in FLOORS:
        if module == prefix or module.startswith(prefix + "."):
            return floor
    return None


def modules():
    for top in ("sitl", "bridge", *DATA):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            yield ".".join(parts), path


def imported(path, module):
    """The absolute names of what ``path`` (module ``module``) imports."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            yield base
            yield from (f"{base}.{a.name}" for a in node.names)


def ours(name):
    return name.split(".")[0] in ("sitl", "bridge", *DATA)


def test_imports_point_downward_only():
    wrong = []
    for module, path in modules():
        mine = floor_of(module)
        for name in imported(path, module):
            if not ours(name) or name.split(".")[0] in DATA and module.split(".")[0] not in DATA:
                continue
            if module.split(".")[0] in DATA:
                wrong.append(f"{module} (data) imports {name}")
                continue
            theirs = floor_of(name)
            if theirs is not None and mine is not None and theirs > mine:
                wrong.append(f"{module} (floor {mine}) imports {name} (floor {theirs})")
    assert not wrong, "\n".join(wrong)


def test_every_module_is_on_a_floor():
    loose = [m for m, _ in modules() if m.split(".")[0] not in DATA and floor_of(m) is None]
    assert loose == ["sitl"], loose


@pytest.mark.parametrize("folder", DATA)
def test_data_folders_hold_data(folder):
    code = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / folder).rglob("*.py"))
    assert code == [f"{folder}/__init__.py"]
    assert len((ROOT / folder / "__init__.py").read_text().splitlines()) <= 8


def test_the_checker_sees_an_upward_import(tmp_path):
    """The check can fail: a physics module importing the runtime is caught."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from sitl.runtime import loop\n")
    names = list(imported(bad, "sitl.physics.bad"))
    assert "sitl.runtime.loop" in names
    assert floor_of("sitl.runtime.loop") > floor_of("sitl.physics.bad")
