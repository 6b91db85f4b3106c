"""The package layout: every folder is a mapped package, imports use the namespace."""

from __future__ import annotations

import re
import tomllib
from importlib.metadata import entry_points

from tests.conftest import ROOT

PARTS = ("encoder", "server", "client", "shaders")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_part_folder_holds_its_part_of_the_namespace():
    tool = _pyproject()["tool"]["setuptools"]
    assert sorted(tool["packages"]) == sorted(["wavetex", *(f"wavetex.{p}" for p in PARTS)])
    # the path of a file is its import name: <part>/wavetex/<part>/...; the top-level
    # package (the public API) lives with the encoder, the ground everything stands on
    assert tool["package-dir"] == {
        "wavetex": "encoder/wavetex",
        **{f"wavetex.{p}": f"{p}/wavetex/{p}" for p in PARTS},
    }
    for part in PARTS:
        loose = [f.name for f in (ROOT / part).iterdir() if f.suffix in (".py", ".glsl")]
        assert not loose, f"{part}/ has modules outside {part}/wavetex/{part}/: {loose}"
        # setuptools installs a subpackage only when packages names it
        for init in (ROOT / part / "wavetex" / part).rglob("__init__.py"):
            name = ".".join(init.parent.relative_to(ROOT / part).parts)
            assert name in tool["packages"], f"{name} is missing from packages"


def test_no_module_imports_a_bare_folder_name():
    bare = re.compile(rf"^\s*(from|import)\s+({'|'.join(PARTS)})(\.|\s|$)", re.M)
    for part in (*PARTS, "tests"):
        for path in (ROOT / part).rglob("*.py"):
            assert not bare.search(path.read_text()), f"{path} imports a bare folder name"


def test_encoder_commands_are_registered():
    names = {ep.name for ep in entry_points(group="wavetex.commands")}
    assert {"encode", "info", "decode", "demo"} <= names


def test_the_core_does_not_import_the_parts_built_on_it():
    above = re.compile(r"^\s*(from|import)\s+wavetex\.(server|client)\b", re.M)
    for path in (ROOT / "encoder").rglob("*.py"):
        found = above.search(path.read_text())
        assert not found, f"{path} imports wavetex.{found and found[2]}"
