"""wavetex.client: headless OpenGL rendering of ``.wct`` containers on EGL.

PyOpenGL picks its platform on first import, so importing this package selects EGL
(``PYOPENGL_PLATFORM=egl``); it refuses to load after OpenGL was set up for another one.
pyglet (which pyrender imports for its viewer) is put in headless mode, so no X libraries
are needed (a slim container has none).
"""

import os
import sys

if "OpenGL.platform" in sys.modules and os.environ.get("PYOPENGL_PLATFORM") != "egl":
    raise ImportError("wavetex.client needs PYOPENGL_PLATFORM=egl: import it before OpenGL")
os.environ["PYOPENGL_PLATFORM"] = "egl"
os.environ.setdefault("PYGLET_HEADLESS", "true")
