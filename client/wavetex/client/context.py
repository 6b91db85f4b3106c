"""A headless OpenGL context on EGL: no window system, no surface (render into FBOs).

Each EGL device is tried in turn (Mesa's llvmpipe is a "software" device; NVIDIA's are
listed the same way) for an OpenGL 3.3 core context, or OpenGL ES 3.0 with ``es=True``.
"""

from __future__ import annotations

import ctypes
import importlib.util
from types import TracebackType
from typing import Any

import wavetex.client  # noqa: F401  (selects the EGL platform before OpenGL loads)


class GLUnavailable(RuntimeError):
    """No EGL library, device or context here (a machine without EGL, not a bug)."""


class HeadlessContext:
    """An EGL context made current on creation; ``close()`` (or ``with``) releases it."""

    def __init__(self, es: bool = False) -> None:
        if importlib.util.find_spec("OpenGL") is None:
            raise ModuleNotFoundError("wavetex.client needs PyOpenGL (pip install PyOpenGL)")
        try:
            from OpenGL import EGL
            from OpenGL.EGL.EXT.device_base import eglQueryDevicesEXT
            from OpenGL.EGL.EXT.platform_device import EGL_PLATFORM_DEVICE_EXT
            from OpenGL.error import NullFunctionError
        except (ImportError, OSError, AttributeError) as exc:  # no libEGL, or too old
            raise GLUnavailable(f"EGL is not available: {exc}") from None
        self._egl = EGL
        count = EGL.EGLint()
        devices = (EGL.EGLDeviceEXT * 16)()
        try:
            # PyOpenGL's stubs do not list ctypes byref pointers, which it accepts
            eglQueryDevicesEXT(16, devices, ctypes.byref(count))  # type: ignore[arg-type]
        except (EGL.EGLError, NullFunctionError) as exc:
            raise GLUnavailable(f"EGL cannot list devices: {exc}") from None
        errors = []
        for device in devices[: count.value]:
            try:
                self._create(device, EGL_PLATFORM_DEVICE_EXT, es)
                return
            except (EGL.EGLError, NullFunctionError, GLUnavailable) as exc:
                errors.append(f"{type(exc).__name__} {getattr(exc, 'err', exc)}")
        raise GLUnavailable(f"no EGL device gave a context ({count.value} devices: {errors})")

    def _attribs(self, values: list[int]) -> Any:
        """An EGL attribute list: ``values`` (name, value pairs) then EGL_NONE."""
        return (self._egl.EGLint * (len(values) + 1))(*values, self._egl.EGL_NONE)

    def _create(self, device: Any, platform: int, es: bool) -> None:
        EGL = self._egl
        display = EGL.eglGetPlatformDisplay(platform, device, None)
        major, minor = EGL.EGLint(), EGL.EGLint()
        if not EGL.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
            raise GLUnavailable("eglInitialize failed")
        renderable = EGL.EGL_OPENGL_ES3_BIT if es else EGL.EGL_OPENGL_BIT
        attribs = self._attribs(
            [EGL.EGL_SURFACE_TYPE, EGL.EGL_PBUFFER_BIT, EGL.EGL_RENDERABLE_TYPE, renderable]
        )
        config, found = EGL.EGLConfig(), EGL.EGLint()
        ok = EGL.eglChooseConfig(display, attribs, ctypes.byref(config), 1, ctypes.byref(found))
        if not ok or not found.value:
            raise GLUnavailable("no EGL config renders " + ("OpenGL ES 3" if es else "OpenGL"))
        EGL.eglBindAPI(EGL.EGL_OPENGL_ES_API if es else EGL.EGL_OPENGL_API)
        version = [EGL.EGL_CONTEXT_MAJOR_VERSION, 3, EGL.EGL_CONTEXT_MINOR_VERSION, 0 if es else 3]
        if not es:
            core = EGL.EGL_CONTEXT_OPENGL_CORE_PROFILE_BIT
            version += [EGL.EGL_CONTEXT_OPENGL_PROFILE_MASK, core]
        context = EGL.eglCreateContext(display, config, EGL.EGL_NO_CONTEXT, self._attribs(version))
        if not context:
            raise GLUnavailable("eglCreateContext failed")
        self.display, self.context = display, context
        self.make_current()

    def make_current(self) -> None:
        """Make this context current again (after another one was)."""
        EGL = self._egl
        surface = EGL.EGL_NO_SURFACE
        if not EGL.eglMakeCurrent(self.display, surface, surface, self.context):
            raise GLUnavailable("eglMakeCurrent failed")

    def close(self) -> None:
        """Release and destroy the context. The display stays initialized: EGL shares it
        between the contexts of a device, and eglTerminate would end them all."""
        EGL = self._egl
        surface = EGL.EGL_NO_SURFACE
        EGL.eglMakeCurrent(self.display, surface, surface, EGL.EGL_NO_CONTEXT)
        EGL.eglDestroyContext(self.display, self.context)

    def __enter__(self) -> HeadlessContext:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
