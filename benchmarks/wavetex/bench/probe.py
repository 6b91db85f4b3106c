"""What a benchmark names beside its numbers: the machine, package versions, the commit
of the code it ran and the load average; the GL renderer where it renders.

One of each for every benchmark (``wavetex bench``'s sections, the encoder, service and
stress benchmarks), so that their reports name the same things the same way.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path

CHECKOUT = Path(__file__).resolve().parents[3]  # benchmarks/wavetex/bench/ -> the checkout
PACKAGES = (
    "numpy",
    "numba",
    "PyWavelets",
    "zfpy",
    "etcpak",
    "texture2ddecoder",
    "glymur",
    "onnx",
    "onnxruntime",
    "PyOpenGL",
    "pyrender-maintained",
    "matplotlib",
    "OpenImageIO",
)


def machine() -> str:
    """CPU model, cores, RAM, OS and Python, in one line."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (
        f"{cpu}, {os.cpu_count()} cores, {ram:.1f} GiB RAM, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}"
    )


def version(package: str) -> str:
    """The installed version of ``package``, or ``"absent"``."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


def versions(packages: Sequence[str] = PACKAGES) -> dict[str, str]:
    """wavetex's and each of ``packages``' version; the OpenJPEG glymur found, if any."""
    out = {"wavetex": version("wavetex"), **{p: version(p) for p in packages}}
    with contextlib.suppress(Exception):
        import glymur

        out["openjpeg"] = str(glymur.version.openjpeg_version)
    return out


def commit(paths: Sequence[str] = ()) -> str:
    """The short HEAD of the checkout and what differs from it: the tracked files under
    ``paths`` that the run used (``+ uncommitted changes to ...``), or without ``paths``
    any tracked change (``(modified tree)``); ``unknown`` outside a git checkout."""

    def git(*args: str) -> str:
        r = subprocess.run(["git", *args], cwd=CHECKOUT, capture_output=True, text=True,
                           timeout=10)  # fmt: skip
        return r.stdout

    try:
        head = git("rev-parse", "--short", "HEAD").strip() or "unknown"
        if not paths:
            dirty = git("status", "--porcelain", "--untracked-files=no")
            return head + (" (modified tree)" if dirty else "")
        changed = [line[3:] for line in git("status", "--porcelain", "--", *paths).splitlines()]
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return head + (f" + uncommitted changes to {', '.join(changed)}" if changed else "")


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as ``"0.52 0.61 0.70"``."""
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def gl_renderer() -> str:
    """The renderer and version of the current GL context."""
    from OpenGL import GL

    return f"{GL.glGetString(GL.GL_RENDERER).decode()} ({GL.glGetString(GL.GL_VERSION).decode()})"


def egl_renderer() -> str | None:
    """The GL renderer name of a new headless EGL context, or None where there is none."""
    try:
        import wavetex.client  # noqa: F401  (EGL before any OpenGL import)
        from wavetex.client.context import HeadlessContext

        with HeadlessContext():
            from OpenGL import GL

            return str(GL.glGetString(GL.GL_RENDERER).decode())
    except Exception:  # no EGL here: the GLSL rows are left out
        return None
