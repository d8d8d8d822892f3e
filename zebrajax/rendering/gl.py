"""Headless OpenGL for pyrender, set up here so a user never exports anything.

The platform (EGL by default, OSMesa with ``backend="osmesa"`` or ``ZEBRAJAX_GL_BACKEND=osmesa``)
is chosen before pyrender is first imported, and the known pyrender fixes live in
:func:`_patch_pyrender`:

1. pyrender renders offscreen into a 4x MSAA framebuffer and enables ``GL_MULTISAMPLE``; silhouette
   pixels then blend into colours that are no code.  ``GL_MULTISAMPLE`` is turned off, so every
   pixel holds exactly one face's colour.
2. numpy 2 removed ``np.infty``, which pyrender's bounds properties still use; the alias is added.
3. pyrender's EGL ``delete_context`` calls ``eglTerminate`` on the display, which every context of
   the process shares: closing one renderer would kill all others.  Only the context is destroyed.
4. ``Scene.light_nodes`` is a set, so the shader's lights (and the order it sums them in) follow
   the nodes' memory addresses: the same scene rendered in another process, or after other
   images, could differ in a pixel by one level.  The lights come sorted by value instead (kind,
   pose, colour, intensity), so an image is a function of its scene alone.
"""

from __future__ import annotations

import os
import sys

import numpy as np

BACKENDS = ("egl", "osmesa")
_pyrender = None  # the patched module, once imported (the import is process-wide anyway)


def _patch_pyrender(pyrender) -> None:
    """The pyrender fixes (see the module docstring); idempotent."""
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender's Mesh.bounds / Scene.bounds use the numpy-1 alias
    prr = pyrender.renderer
    if not getattr(prr, "_zebrajax_no_multisample", False):
        gl_enable = prr.glEnable

        def _gl_enable(cap, _enable=gl_enable, _prr=prr):
            if cap == _prr.GL_MULTISAMPLE:
                return _prr.glDisable(cap)
            return _enable(cap)

        prr.glEnable = _gl_enable
        prr._zebrajax_no_multisample = True
    scene_cls = pyrender.Scene
    if not getattr(scene_cls, "_zebrajax_ordered_lights", False):
        scene_cls.light_nodes = property(_light_nodes_by_value)
        scene_cls._zebrajax_ordered_lights = True
    if os.environ.get("PYOPENGL_PLATFORM") == "egl":
        from pyrender.platforms import egl

        if not getattr(egl.EGLPlatform, "_zebrajax_keep_display", False):

            def _delete_context(self):
                from OpenGL.EGL import (eglDestroyContext, eglMakeCurrent, EGL_NO_CONTEXT,
                                        EGL_NO_SURFACE)

                if self._egl_display is not None and self._egl_context is not None:
                    eglMakeCurrent(self._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE,
                                   EGL_NO_CONTEXT)
                    eglDestroyContext(self._egl_display, self._egl_context)
                self._egl_context = None
                self._egl_display = None  # shared: terminated at process exit, not here

            egl.EGLPlatform.delete_context = _delete_context
            egl.EGLPlatform._zebrajax_keep_display = True


def _light_nodes_by_value(scene) -> list:
    """The scene's light nodes in an order set by their values, not their addresses (fix 4)."""
    nodes = scene.point_light_nodes | scene.spot_light_nodes | scene.directional_light_nodes

    def key(n):
        light = n.light
        return (type(light).__name__, tuple(np.asarray(scene.get_pose(n), float).ravel()),
                tuple(np.asarray(light.color, float).ravel()), float(light.intensity),
                n.name or "")

    return sorted(nodes, key=key)


def load_pyrender(backend: str | None = None):
    """Import pyrender on a headless OpenGL platform and patch it; returns the module."""
    global _pyrender  # the import is process-wide anyway: cache the patched module
    backend = backend or os.environ.get("ZEBRAJAX_GL_BACKEND", "egl")
    if backend not in BACKENDS:
        raise ValueError(f"GL backend must be one of {BACKENDS}, got {backend!r}")
    current = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL" in sys.modules and current not in (None, backend):
        raise RuntimeError(
            f"PyOpenGL was already imported with PYOPENGL_PLATFORM={current!r}; zebrajax needs "
            f"{backend!r}. Import zebrajax.rendering before anything that imports OpenGL, or set "
            f"ZEBRAJAX_GL_BACKEND={current}"
        )
    if _pyrender is not None:
        return _pyrender
    os.environ["PYOPENGL_PLATFORM"] = backend
    try:
        import pyrender
    except ImportError as e:
        raise RuntimeError(
            f"cannot import pyrender with PYOPENGL_PLATFORM={backend} ({e}). On Debian/Ubuntu "
            "install the GL libraries: apt-get install -y --no-install-recommends libegl1 libgl1 "
            "libgl1-mesa-dri (and libosmesa6 for OSMesa)"
        ) from e
    _patch_pyrender(pyrender)
    _pyrender = pyrender
    return pyrender
