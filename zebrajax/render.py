"""Headless rendering with pyrender: exact code maps, depth, masks and shaded RGB.

Set-up happens here, so a user never exports anything: the OpenGL platform (EGL by default,
OSMesa with ``backend="osmesa"`` or ``ZEBRAJAX_GL_BACKEND=osmesa``) is chosen before pyrender is
first imported, and the known pyrender fixes live in :func:`_patch_pyrender`:

1. pyrender renders offscreen into a 4x MSAA framebuffer and enables ``GL_MULTISAMPLE``; silhouette
   pixels then blend into colours that are no code.  ``GL_MULTISAMPLE`` is turned off, so every
   pixel holds exactly one face's colour.
2. numpy 2 removed ``np.infty``, which pyrender's bounds properties still use; the alias is added.
3. pyrender's EGL ``delete_context`` calls ``eglTerminate`` on the display, which every context of
   the process shares: closing one renderer would kill all others.  Only the context is destroyed.

Conventions: OpenCV camera (x right, y down, z forward), ``K`` from the dataset, millimetres, any
image size.  Two pixel-centre conventions:

- ``pixel_center="opencv"`` (the default for code maps and RGB): pixel (row v, column u) shows the
  surface point that projects to (u, v) with OpenCV's integer pixel centres.  OpenGL samples pixel
  i at window coordinate i + 0.5, so the principal point is shifted by +0.5 px to get this exactly.
- ``pixel_center="bop"`` (alias "opengl"): the unshifted projection, in which pixel i shows
  u = i + 0.5.  This is what the BOP toolkit's renderer and the official ZebraPose label renderer
  do: on the real LM-O test images it reproduces every in-image ``bbox_obj`` of
  ``scene_gt_info.json`` exactly (75 of 75, against 6 of 75 for "opencv", all within 1 px), so
  :class:`SceneAnnotator` uses it by default for masks and ``scene_gt_info``.

Code maps: each face is drawn in the flat colour of its face code (24-bit RGB, no lighting, no
interpolation); the object mask comes from the depth buffer (depth > 0), so code 0 and background
never mix up.  Background is ``BACKGROUND = -1`` in the int32 maps this module returns.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

BACKGROUND = -1
BACKENDS = ("egl", "osmesa")
PIXEL_CENTERS = ("opencv", "bop", "opengl")
_pyrender = None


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
    if os.environ.get("PYOPENGL_PLATFORM") == "egl":
        from pyrender.platforms import egl

        if not getattr(egl.EGLPlatform, "_zebrajax_keep_display", False):

            def _delete_context(self):
                from OpenGL.EGL import eglDestroyContext, eglMakeCurrent, EGL_NO_CONTEXT, EGL_NO_SURFACE

                if self._egl_display is not None and self._egl_context is not None:
                    eglMakeCurrent(self._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
                    eglDestroyContext(self._egl_display, self._egl_context)
                self._egl_context = None
                self._egl_display = None  # shared: terminated at process exit, not here

            egl.EGLPlatform.delete_context = _delete_context
            egl.EGLPlatform._zebrajax_keep_display = True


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
            f"{backend!r}. Import zebrajax.render before anything that imports OpenGL, or set "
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


def codes_to_rgb(codes: np.ndarray) -> np.ndarray:
    """(...,) codes < 2**24 -> (..., 3) uint8 colours, R = bits 16-23, G = 8-15, B = 0-7."""
    c = np.asarray(codes, np.uint32)
    return np.stack([(c >> 16) & 255, (c >> 8) & 255, c & 255], axis=-1).astype(np.uint8)


def rgb_to_codes(rgb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`codes_to_rgb`: (..., 3) uint8 -> (...,) int32."""
    rgb = np.asarray(rgb).astype(np.int32)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


@dataclasses.dataclass
class _Model:
    mesh: object  # pyrender.Mesh, uploaded once
    nodes: list  # pyrender.Nodes showing it, one per instance rendered at once
    vertices: np.ndarray  # (N, 3) float64 mm, for the near/far range


class Renderer:
    """An offscreen renderer for one image size, holding uploaded objects.

    Objects are registered once (``add_code_model``, ``add_mask_model``, ``add_color_model``) under
    a key and then rendered at any pose.  Not thread-safe; use one per process.

    Args:
      width, height: image size in pixels.
      backend: "egl" (default) or "osmesa".
      pixel_center: "opencv" (exact integer pixel centres) or "bop"/"opengl" (the BOP toolkit's and
        the official renderer's convention).
    """

    def __init__(self, width: int, height: int, backend: str | None = None,
                 pixel_center: str = "opencv"):
        if pixel_center not in PIXEL_CENTERS:
            raise ValueError(f"pixel_center must be one of {PIXEL_CENTERS}, got {pixel_center!r}")
        if width < 1 or height < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self._pr = load_pyrender(backend)
        self.width, self.height = int(width), int(height)
        self.pixel_offset = 0.5 if pixel_center == "opencv" else 0.0
        self._renderer = self._pr.OffscreenRenderer(self.width, self.height)
        self._scene = self._pr.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[1.0, 1.0, 1.0])
        self._camera_node = None
        self._models: dict[object, _Model] = {}
        self._lights: list = []

    # ------------------------------------------------------------------ objects

    def _add(self, key, mesh, vertices) -> None:
        if key in self._models:
            for node in self._models[key].nodes:
                self._scene.remove_node(node)
        self._models[key] = _Model(mesh, [], np.asarray(vertices, np.float64))

    def has(self, key) -> bool:
        return key in self._models

    def add_code_model(self, key, vertices: np.ndarray, faces: np.ndarray, face_codes: np.ndarray):
        """Register a mesh whose faces are drawn in their face-code colours (flat, exact)."""
        import trimesh

        face_codes = np.asarray(face_codes)
        if face_codes.size and int(face_codes.max()) >= 2**24:
            raise ValueError("face codes must fit in 24 bits to be rendered as RGB")
        rgba = np.concatenate([codes_to_rgb(face_codes), np.full((len(faces), 1), 255, np.uint8)], 1)
        tm = trimesh.Trimesh(vertices, faces, process=False)
        tm.visual = trimesh.visual.ColorVisuals(tm, face_colors=rgba)
        self._add(key, self._pr.Mesh.from_trimesh(tm, smooth=False), vertices)

    def add_mask_model(self, key, vertices: np.ndarray, faces: np.ndarray):
        """Register a mesh used for depth and silhouettes only."""
        import trimesh

        tm = trimesh.Trimesh(vertices, faces, process=False)
        self._add(key, self._pr.Mesh.from_trimesh(tm, smooth=False), vertices)

    def add_color_model(self, key, vertices, faces, vertex_colors=None, texture_mesh=None,
                        metallic: float = 0.0, roughness: float = 0.7):
        """Register a shaded mesh: per-vertex colours, or a textured trimesh (``texture_mesh``)."""
        import trimesh

        if texture_mesh is not None:
            mesh = self._pr.Mesh.from_trimesh(texture_mesh, smooth=True)
            self._add(key, mesh, np.asarray(texture_mesh.vertices))
            return
        tm = trimesh.Trimesh(vertices, faces, process=False)
        if vertex_colors is None:
            colors = np.full((len(tm.vertices), 4), 0.7, np.float32)
        else:
            vc = np.asarray(vertex_colors, np.float32)[:, :3] / 255.0
            colors = np.concatenate([vc, np.ones((len(vc), 1), np.float32)], 1)
        # A primitive built by hand: pyrender's from_trimesh drops vertex colours whenever a
        # material is given, and its default vertex-colour material is alpha-blended.
        material = self._pr.MetallicRoughnessMaterial(
            metallicFactor=metallic, roughnessFactor=roughness,
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], alphaMode="OPAQUE")
        prim = self._pr.Primitive(
            positions=np.asarray(tm.vertices, np.float32),
            normals=np.asarray(tm.vertex_normals, np.float32),
            indices=np.asarray(tm.faces, np.uint32), color_0=colors, material=material, mode=4)
        mesh = self._pr.Mesh([prim])
        self._add(key, mesh, tm.vertices)

    # ------------------------------------------------------------------ rendering

    def _set_camera(self, K: np.ndarray, poses: list[np.ndarray], keys: list) -> bool:
        """Place the camera; near/far from the posed vertices. False if nothing is in front."""
        zmin, zmax = np.inf, -np.inf
        for key, T in zip(keys, poses):
            z = self._models[key].vertices @ T[2, :3] + T[2, 3]
            zmin, zmax = min(zmin, float(z.min())), max(zmax, float(z.max()))
        if not zmax > 0:
            return False
        znear = max(zmin * 0.9, 1e-3 * zmax, 1.0) if zmin > 0 else max(1e-3 * zmax, 0.1)
        zfar = zmax * 1.1 + 1.0
        K = np.asarray(K, np.float64)
        cam = self._pr.IntrinsicsCamera(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + self.pixel_offset, cy=K[1, 2] + self.pixel_offset,
            znear=znear, zfar=zfar)
        if self._camera_node is not None:
            self._scene.remove_node(self._camera_node)
        # pyrender's camera looks down -z with +y up: OpenCV -> OpenGL is diag(1, -1, -1).
        self._camera_node = self._pr.Node(camera=cam, matrix=np.diag([1.0, -1.0, -1.0, 1.0]))
        self._scene.add_node(self._camera_node)
        return True

    def _render(self, keys: list, poses: list[np.ndarray], K: np.ndarray, flags: int):
        for key in keys:
            if key not in self._models:
                raise KeyError(f"object {key!r} is not registered in this renderer")
        # One scene node per instance: the same object may appear several times in an image.
        used: dict = {}
        for key, T in zip(keys, poses):
            m = self._models[key]
            i = used.get(key, 0)
            if i == len(m.nodes):
                node = self._pr.Node(mesh=m.mesh, matrix=np.eye(4))
                self._scene.add_node(node)
                m.nodes.append(node)
            self._scene.set_pose(m.nodes[i], T)
            used[key] = i + 1
        # Unused objects are hidden, not removed: pyrender frees the GPU buffers of a mesh that
        # leaves the scene, and re-uploading a 400k-face mesh per render is slow.  Spare
        # instance nodes of a visible object are parked behind the camera (clipped).
        parked = np.eye(4)
        parked[2, 3] = -1e9
        for key, m in self._models.items():
            n = used.get(key, 0)
            m.mesh.is_visible = n > 0
            for node in m.nodes[n:]:
                self._scene.set_pose(node, parked)
        if not self._set_camera(K, poses, keys):
            return None
        return self._renderer.render(self._scene, flags=flags)

    def render_codes(self, key, R: np.ndarray, t: np.ndarray, K: np.ndarray):
        """Code map and depth of one object alone (amodal).

        Returns:
          codes: (H, W) int32, the face code of the front-most surface, BACKGROUND elsewhere.
          depth: (H, W) float32, z along the optical axis in mm, 0 for background.
        """
        flags = self._pr.RenderFlags.FLAT
        out = self._render([key], [pose_matrix(R, t)], K, flags)
        if out is None:
            return (np.full((self.height, self.width), BACKGROUND, np.int32),
                    np.zeros((self.height, self.width), np.float32))
        color, depth = out
        codes = rgb_to_codes(color[..., :3])
        codes[depth <= 0] = BACKGROUND
        return codes, depth.astype(np.float32)

    def render_depth(self, key, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(H, W) float32 depth (mm, 0 = background) of one object alone."""
        out = self._render([key], [pose_matrix(R, t)], K, self._pr.RenderFlags.DEPTH_ONLY)
        if out is None:
            return np.zeros((self.height, self.width), np.float32)
        return out.astype(np.float32)

    def render_rgb(self, keys: list, poses: list[np.ndarray], K: np.ndarray, lights=(),
                   ambient=(0.3, 0.3, 0.3)):
        """Shaded RGB and depth of several objects together.

        Args:
          keys: registered colour models; poses: (4, 4) model -> camera, mm.
          lights: (kind, colour (3,), intensity, direction (3,)) tuples; the direction is the one
            the light travels, in the OpenCV camera frame ((0, 0, 1) is a head light); kind
            "directional" or "point" (point lights sit at ``-direction * 1000`` mm).
          ambient: ambient light colour.
        Returns:
          rgb (H, W, 3) uint8, depth (H, W) float32 mm.
        """
        for node in self._lights:
            self._scene.remove_node(node)
        self._lights = []
        for kind, colour, intensity, direction in lights:
            d = np.asarray(direction, np.float64)
            d = d / np.linalg.norm(d)
            pose = _look_along(d)
            if kind == "directional":
                light = self._pr.DirectionalLight(color=colour, intensity=intensity)
            elif kind == "point":
                light = self._pr.PointLight(color=colour, intensity=intensity)
                pose[:3, 3] = -d * 1000.0
            else:
                raise ValueError(f"light kind must be 'directional' or 'point', got {kind!r}")
            # The scene's world frame is the OpenCV camera frame: no axis flip for lights.
            node = self._pr.Node(light=light, matrix=pose)
            self._scene.add_node(node)
            self._lights.append(node)
        self._scene.ambient_light = np.asarray(ambient, np.float64)
        try:
            out = self._render(list(keys), list(poses), K, self._pr.RenderFlags.NONE)
        finally:
            self._scene.ambient_light = np.ones(3)
            for node in self._lights:
                self._scene.remove_node(node)
            self._lights = []
        if out is None:
            return (np.zeros((self.height, self.width, 3), np.uint8),
                    np.zeros((self.height, self.width), np.float32))
        color, depth = out
        return color[..., :3].copy(), depth.astype(np.float32)

    def resize(self, width: int, height: int) -> None:
        """Change the image size (re-allocates the framebuffer)."""
        self.width, self.height = int(width), int(height)
        self._renderer.viewport_width = self.width
        self._renderer.viewport_height = self.height

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _look_along(d: np.ndarray) -> np.ndarray:
    """A (4, 4) pose in OpenCV camera coordinates whose -z axis points along ``d``."""
    z = -d
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    return T


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) from R (3, 3) and t (3,) mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, np.float64).reshape(3)
    return T


def visible_masks(depths: list[np.ndarray]) -> list[np.ndarray]:
    """Visible masks from the individual depth renders of the objects of one image.

    A pixel belongs to the object with the smallest positive depth (ties: the lower index), so the
    visible masks are disjoint and their union is the union of the full masks.

    Args:
      depths: per object (H, W) depth, 0 = not covered.
    Returns:
      per object (H, W) bool visible mask.
    """
    if not depths:
        return []
    stack = np.stack([np.where(d > 0, d, np.inf) for d in depths])  # (n, H, W)
    front = np.argmin(stack, axis=0)
    covered = np.isfinite(stack).any(axis=0)
    return [(front == i) & covered for i in range(len(depths))]


def bbox_from_mask(mask: np.ndarray, offset=(0, 0)) -> list[int]:
    """BOP box [x, y, w, h] of a mask with w = x_max - x_min (toolkit ``calc_2d_bbox``).

    ``offset`` (ox, oy) is subtracted, for masks rendered on an enlarged canvas.  An empty mask gives
    [-1, -1, -1, -1], as in BOP's ``scene_gt_info``.
    """
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()) - offset[0], int(ys.min()) - offset[1]
    return [x0, y0, int(xs.max()) - int(xs.min()), int(ys.max()) - int(ys.min())]


# --------------------------------------------------------------------------------------------
# Scene annotation: full and visible masks and BOP's scene_gt_info values.
# --------------------------------------------------------------------------------------------


def _leaves_image(vertices: np.ndarray, T: np.ndarray, K: np.ndarray, width: int, height: int) -> bool:
    """Whether any posed vertex projects outside the image (or lies behind the camera)."""
    p = vertices @ T[:3, :3].T + T[:3, 3]
    if np.any(p[:, 2] <= 0):
        return True
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return bool(u.min() < -0.5 or v.min() < -0.5 or u.max() > width - 0.5 or v.max() > height - 0.5)


class SceneAnnotator:
    """Full masks, visible masks and ``scene_gt_info`` entries for the objects of an image.

    It computes them as the BOP toolkit's ``calc_gt_info.py`` does: ``px_count_all`` and
    ``bbox_obj`` over the whole silhouette, also the part outside the image (rendered on a canvas
    three times the image size), ``px_count_visib`` and ``bbox_visib`` over the visible mask inside
    the image, ``visib_fract = px_count_visib / px_count_all``, and boxes [-1, -1, -1, -1] when
    nothing is visible.  Occlusion comes from the other objects of the scene only (there is no
    sensor depth), so ``px_count_valid`` is the in-image full-silhouette count.
    """

    def __init__(self, width: int, height: int, backend: str | None = None,
                 pixel_center: str = "bop"):
        self.width, self.height = width, height
        self._backend, self._pixel_center = backend, pixel_center
        self.renderer = Renderer(width, height, backend, pixel_center)
        self._large: Renderer | None = None
        self._meshes: dict[object, tuple[np.ndarray, np.ndarray]] = {}

    def add(self, key, vertices: np.ndarray, faces: np.ndarray) -> None:
        vertices = np.asarray(vertices, np.float64)
        self._meshes[key] = (vertices, np.asarray(faces))
        self.renderer.add_mask_model(key, vertices, faces)
        if self._large is not None:
            self._large.add_mask_model(key, vertices, faces)

    def has(self, key) -> bool:
        return key in self._meshes

    def _large_renderer(self) -> Renderer:
        if self._large is None:
            self._large = Renderer(3 * self.width, 3 * self.height, self._backend, self._pixel_center)
            for key, (v, f) in self._meshes.items():
                self._large.add_mask_model(key, v, f)
        return self._large

    def annotate(self, keys: list, Rs: list, ts: list, K: np.ndarray) -> list[dict]:
        """Per instance: {"mask", "mask_visib", "depth", "gt_info"} (gt_info as in BOP's JSON)."""
        K = np.asarray(K, np.float64)
        poses = [pose_matrix(R, t) for R, t in zip(Rs, ts)]
        depths = [self.renderer.render_depth(k, T[:3, :3], T[:3, 3], K) for k, T in zip(keys, poses)]
        visib = visible_masks(depths)
        out = []
        for key, T, depth, mv in zip(keys, poses, depths, visib):
            mask = depth > 0
            px_all = int(mask.sum())
            offset = (0, 0)
            large_mask = mask
            if _leaves_image(self._meshes[key][0], T, K, self.width, self.height):
                K_large = K.copy()
                K_large[0, 2] += self.width
                K_large[1, 2] += self.height
                large_mask = self._large_renderer().render_depth(key, T[:3, :3], T[:3, 3], K_large) > 0
                px_all = int(large_mask.sum())
                offset = (self.width, self.height)
            px_visib = int(mv.sum())
            info = {
                "bbox_obj": bbox_from_mask(large_mask, offset) if px_visib > 0 else [-1, -1, -1, -1],
                "bbox_visib": bbox_from_mask(mv),
                "px_count_all": px_all,
                "px_count_valid": int(mask.sum()),
                "px_count_visib": px_visib,
                "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
            }
            out.append({"mask": mask, "mask_visib": mv, "depth": depth, "gt_info": info})
        return out

    def close(self) -> None:
        self.renderer.close()
        if self._large is not None:
            self._large.close()


# --------------------------------------------------------------------------------------------
# Code-map files.
# --------------------------------------------------------------------------------------------


def write_code_map(path: str, codes: np.ndarray) -> None:
    """Write an (H, W) int code map (BACKGROUND = -1) losslessly and atomically.

    Format: an 8-bit 3-channel PNG holding ``value = code + 1`` (0 = background) as
    R = value >> 16, G = (value >> 8) & 255, B = value & 255 in RGB order (codes up to 2**24 - 2).
    """
    import cv2

    codes = np.asarray(codes)
    if codes.max(initial=-1) >= 2**24 - 1:
        raise ValueError(f"{path}: codes must be < 2**24 - 1 to be stored")
    value = (codes.astype(np.int64) + 1).astype(np.uint32)
    rgb = codes_to_rgb(value)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    if not cv2.imwrite(tmp, rgb[:, :, ::-1]):
        raise OSError(f"cannot write {tmp}")
    os.replace(tmp, path)


def read_code_map(path: str) -> np.ndarray:
    """Read a code map written by :func:`write_code_map`: (H, W) int32, BACKGROUND = -1."""
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(f"expected code map not found: {path}")
    bgr = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"{path}: not a zebrajax code map (8-bit 3-channel PNG)")
    return rgb_to_codes(bgr[:, :, ::-1]) - 1


def write_mask(path: str, mask: np.ndarray) -> None:
    """Write a BOP mask (0/255 8-bit PNG) atomically."""
    import cv2

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    if not cv2.imwrite(tmp, np.where(mask, 255, 0).astype(np.uint8)):
        raise OSError(f"cannot write {tmp}")
    os.replace(tmp, path)
