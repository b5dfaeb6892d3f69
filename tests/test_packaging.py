"""A regular install has what the editable one has; the code keeps its layering rules."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import REPO

PACKAGE = REPO / "mvs_cli"


def _listed_packages() -> list[str]:
    text = (REPO / "pyproject.toml").read_text()
    block = re.search(r"packages = \[(.*?)\]", text, re.S)
    assert block, "pyproject.toml lists the packages"
    return re.findall(r'"([\w.]+)"', block.group(1))


def test_every_package_folder_is_listed_in_pyproject():
    on_disk = {
        ".".join(p.parent.relative_to(REPO).parts)
        for p in PACKAGE.rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    assert set(_listed_packages()) == on_disk | {"mvs_cli.presets"}


@pytest.mark.slow
def test_wheel_holds_the_presets_and_every_module(tmp_path: Path):
    """`pip install .` and pipx install the wheel: it must carry the presets."""
    out = tmp_path / "dist"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            out,
            REPO,
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = out.glob("mvs_cli-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for preset in ("fast", "default", "high"):
        assert f"mvs_cli/presets/{preset}.yaml" in names
    modules = {p.relative_to(REPO).as_posix() for p in PACKAGE.rglob("*.py")}
    modules = {m for m in modules if "__pycache__" not in m}
    assert modules <= names, sorted(modules - names)


def _stage_sources() -> dict[str, str]:
    return {p.name: p.read_text() for p in (PACKAGE / "stages").glob("*.py")}


@pytest.mark.parametrize(
    "pattern", ["open(", "np.load(", "np.savez", "ws.root /", ".write_text(", ".read_bytes("]
)
def test_stages_neither_open_files_nor_build_paths(pattern: str):
    offenders = [name for name, text in _stage_sources().items() if pattern in text]
    assert offenders == [], f"{pattern!r} in mvs_cli/stages/{offenders}"


def test_stages_import_nothing_from_the_evaluation_package():
    for name, text in _stage_sources().items():
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert not node.module.startswith("mvs_cli.eval"), (name, node.module)
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith("mvs_cli.eval") for a in node.names), name


def test_every_error_is_an_mvs_error_and_lives_in_errors_py():
    from mvs_cli import errors

    defined_elsewhere = []
    for path in PACKAGE.rglob("*.py"):
        if path.name == "errors.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            bases = [getattr(b, "id", getattr(b, "attr", "")) for b in getattr(node, "bases", [])]
            if isinstance(node, ast.ClassDef) and any(
                b.endswith(("Error", "Exception")) for b in bases
            ):
                defined_elsewhere.append(f"{path.relative_to(REPO)}: {node.name}")
    assert defined_elsewhere == []
    for name in dir(errors):
        obj = getattr(errors, name)
        if (
            isinstance(obj, type)
            and issubclass(obj, Exception)
            and obj.__module__ == errors.__name__
        ):
            assert issubclass(obj, errors.MvsError), name
