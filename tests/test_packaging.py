"""The package layout: every folder holds mapped packages, imports use the namespace."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
import uuid
from importlib.metadata import entry_points
from pathlib import Path

from tests.conftest import ROOT

# top-level folder -> the parts of the wavetex namespace it holds (<folder>/wavetex/<part>/)
FOLDERS = {
    "encoder": ("encoder",),
    "server": ("server",),
    "client": ("client",),
    "shaders": ("shaders",),
    "benchmarks": ("check", "bench"),
}
PARTS = tuple(part for parts in FOLDERS.values() for part in parts)


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_part_folder_holds_its_part_of_the_namespace():
    tool = _pyproject()["tool"]["setuptools"]
    assert sorted(tool["packages"]) == sorted(["wavetex", *(f"wavetex.{p}" for p in PARTS)])
    # the path of a file is its import name: <part>/wavetex/<part>/...; the top-level
    # package (the public API) lives with the encoder, the ground everything stands on
    assert tool["package-dir"] == {
        "wavetex": "encoder/wavetex",
        **{f"wavetex.{p}": f"{f}/wavetex/{p}" for f, parts in FOLDERS.items() for p in parts},
    }
    for folder, parts in FOLDERS.items():
        loose = [f.name for f in (ROOT / folder).iterdir() if f.suffix in (".py", ".glsl")]
        assert not loose, f"{folder}/ has modules outside {folder}/wavetex/: {loose}"
        for part in parts:
            # setuptools installs a subpackage only when packages names it
            for init in (ROOT / folder / "wavetex" / part).rglob("__init__.py"):
                name = ".".join(init.parent.relative_to(ROOT / folder).parts)
                assert name in tool["packages"], f"{name} is missing from packages"


def test_no_module_imports_a_bare_folder_name():
    names = "|".join((*FOLDERS, *PARTS))
    bare = re.compile(rf"^\s*(from|import)\s+({names})(\.|\s|$)", re.M)
    for folder in (*FOLDERS, "tests"):
        for path in (ROOT / folder).rglob("*.py"):
            assert not bare.search(path.read_text()), f"{path} imports a bare folder name"


def test_encoder_commands_are_registered():
    names = {ep.name for ep in entry_points(group="wavetex.commands")}
    assert {"encode", "info", "decode", "demo", "validate", "bench"} <= names


def test_the_core_does_not_import_the_parts_built_on_it():
    above = re.compile(r"^\s*(from|import)\s+wavetex\.(server|client)\b", re.M)
    for path in (ROOT / "encoder").rglob("*.py"):
        found = above.search(path.read_text())
        assert not found, f"{path} imports wavetex.{found and found[2]}"


def test_the_client_only_renders():
    """Checking and benchmarking stand on the client, never the other way round."""
    above = re.compile(r"^\s*(from|import)\s+wavetex\.(check|bench)\b", re.M)
    for folder in ("encoder", "server", "client", "shaders"):
        for path in (ROOT / folder).rglob("*.py"):
            found = above.search(path.read_text())
            assert not found, f"{path} imports wavetex.{found and found[2]}"
    for name in ("validate", "stress", "bench"):
        assert not (ROOT / "client" / "wavetex" / "client" / f"{name}.py").exists()


def _module_file(name: str) -> Path | None:
    """The file of module ``name`` found from paths alone, as a structure tool would: the
    folders that hold a ``wavetex/`` are the roots (no mapping consulted)."""
    parts = name.split(".")
    for folder in FOLDERS:
        base = ROOT / folder / Path(*parts)
        for candidate in (base.with_suffix(".py"), base / "__init__.py"):
            if candidate.is_file():
                return candidate
    return None


def test_every_wavetex_import_resolves_to_a_file_by_its_path():
    sources = [p for folder in (*FOLDERS, "tests") for p in (ROOT / folder).rglob("*.py")]
    imported: set[str] = set()
    for path in sources:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                imported |= {a.name for a in node.names if a.name.startswith("wavetex")}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("wavetex"):
                assert node.module is not None
                imported.add(node.module)
                # `from wavetex.encoder import container` names a module, not an attribute
                for alias in node.names:
                    if _module_file(f"{node.module}.{alias.name}"):
                        imported.add(f"{node.module}.{alias.name}")
    assert len(imported) > 50  # not vacuous
    unresolved = sorted(name for name in imported if _module_file(name) is None)
    assert unresolved == []
    assert _module_file("wavetex.encoder.no_such_module") is None  # the check can fail


def test_a_new_module_imports_without_reinstalling():
    """The editable install is setuptools' lenient one: it maps package folders, not files."""
    name = f"probe_{uuid.uuid4().hex[:12]}"
    path = ROOT / "encoder" / "wavetex" / "encoder" / f"{name}.py"
    path.write_text("VALUE = 42\n")
    try:
        out = subprocess.run(
            [sys.executable, "-c", f"import wavetex.encoder.{name} as m; print(m.VALUE)"],
            capture_output=True, text=True, cwd=ROOT.parent, check=False,
        )  # fmt: skip
    finally:
        path.unlink()
    assert out.stdout.strip() == "42", out.stderr
