"""Headless rendering with pyrender: exact code maps, depth, masks and shaded RGB.

The OpenGL platform and the pyrender fixes are set up by :mod:`zebrajax.rendering.gl`.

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

Colour: pyrender's fragment shader lights in linear RGB and writes ``pow(linear, 1 / 2.2)``
(:data:`DISPLAY_GAMMA`).  It decodes textures from sRGB itself, but not vertex colours, so
:meth:`Renderer.add_color_model` and :class:`Prop` take vertex colours as stored in a model
(sRGB, what a camera recorded) and decode them here with the shader's own gamma before upload:
a surface under a unit white ambient light renders in its own colour.  Light and ambient colours
are linear radiance (:func:`zebrajax.rendering.photo.kelvin_linear` for a colour temperature).

Code maps: each face is drawn in the flat colour of its face code (24-bit RGB, no lighting, no
interpolation); the object mask comes from the depth buffer (depth > 0), so code 0 and background
never mix up.  Background is ``BACKGROUND = -1`` in the int32 maps this module returns.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from zebrajax.formats.codemap import BACKGROUND, codes_to_rgb, rgb_to_codes
from zebrajax.rendering.gl import load_pyrender

PIXEL_CENTERS = ("opencv", "bop", "opengl")
DISPLAY_GAMMA = 2.2  # pyrender's mesh.frag encodes its output as pow(colour, 1 / 2.2)


def display_to_linear(rgb) -> np.ndarray:
    """Colours as displayed (uint8 0-255, or floats in [0, 1]) -> the linear values whose
    shader output is those colours again: ``(rgb / 255) ** 2.2`` for uint8.  float32."""
    x = np.asarray(rgb)
    x = x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)
    return np.power(np.clip(x, 0.0, 1.0), np.float32(DISPLAY_GAMMA))


@dataclasses.dataclass(frozen=True)
class Prop:
    """A mesh drawn in one RGB render only (a table top, a distractor): vertices (N, 3) mm in
    its own frame, faces (F, 3), ``pose`` (4, 4) to the camera; coloured per vertex
    (``vertex_colors`` (N, 3) uint8), or by ``uv`` (N, 2) into ``texture`` (H, W, 3) uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    pose: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    metallic: float = 0.0
    roughness: float = 0.8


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
        rgba = np.concatenate([codes_to_rgb(face_codes),
                               np.full((len(faces), 1), 255, np.uint8)], 1)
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
        mesh = self._pr.Mesh([self._shaded_primitive(tm, vertex_colors, metallic, roughness)])
        self._add(key, mesh, tm.vertices)

    def _shaded_primitive(self, tm, vertex_colors=None, metallic=0.0, roughness=0.7,
                          uv=None, texture=None):
        """A lit primitive of a trimesh: per-vertex colours (N, 3) uint8 sRGB, or ``uv`` (N, 2)
        into ``texture`` (H, W, 3) uint8 sRGB, or a flat light grey (178 of 255 as displayed).
        Vertex colours are decoded to linear here (:func:`display_to_linear`): the shader
        multiplies them into its linear lighting and decodes only textures itself."""
        if vertex_colors is None:
            vc = np.full((len(tm.vertices), 3), display_to_linear(0.7), np.float32)
        else:
            vc = np.asarray(vertex_colors)[:, :3]
            if vc.dtype != np.uint8:
                raise ValueError(f"vertex colours must be uint8 (0-255 sRGB), got {vc.dtype}")
            vc = display_to_linear(vc)
        colors = np.concatenate([vc, np.ones((len(vc), 1), np.float32)], 1)
        tex = None
        if texture is not None:
            tex = self._pr.Texture(source=np.ascontiguousarray(texture, np.uint8),
                                   source_channels="RGB")
            colors = None
        # A primitive built by hand: pyrender's from_trimesh drops vertex colours whenever a
        # material is given, and its default vertex-colour material is alpha-blended.
        material = self._pr.MetallicRoughnessMaterial(
            metallicFactor=metallic, roughnessFactor=roughness,
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], alphaMode="OPAQUE", baseColorTexture=tex)
        return self._pr.Primitive(
            positions=np.asarray(tm.vertices, np.float32),
            normals=np.asarray(tm.vertex_normals, np.float32),
            texcoord_0=None if uv is None else np.asarray(uv, np.float32),
            indices=np.asarray(tm.faces, np.uint32), color_0=colors, material=material, mode=4)

    # ------------------------------------------------------------------ rendering

    def _set_camera(self, K: np.ndarray, poses: list[np.ndarray], keys: list,
                    props: tuple = ()) -> bool:
        """Place the camera; near/far from the posed vertices. False if nothing is in front."""
        zmin, zmax = np.inf, -np.inf
        posed = [(self._models[key].vertices, T) for key, T in zip(keys, poses)]
        for vertices, T in posed + [(p.vertices, p.pose) for p in props]:
            z = vertices @ T[2, :3] + T[2, 3]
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

    def _render(self, keys: list, poses: list[np.ndarray], K: np.ndarray, flags: int,
                props: tuple = ()):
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
        if not self._set_camera(K, poses, keys, props):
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
                   ambient=(0.3, 0.3, 0.3), props: tuple = (), materials: dict | None = None):
        """Shaded RGB and depth of several objects together.

        Args:
          keys: registered colour models; poses: (4, 4) model -> camera, mm.
          lights: (kind, colour (3,) linear RGB, intensity, vector (3,)) tuples in the OpenCV
            camera frame:
            kind "directional" (the vector is the direction the light travels; (0, 0, 1) is a
            head light), "point" (the light sits at ``-vector * 1000`` mm) or "point_at" (the
            vector is the light's position, mm).
          ambient: ambient light colour, linear RGB (a white surface under ambient ``a`` and no
            other light renders as ``a ** (1 / 2.2)``).
          props: :class:`Prop` meshes drawn for this image only (a table, distractors); they
            cover the objects in the RGB and the depth like any other surface.
          materials: {key: (metallic, roughness)} for this image (default: as registered).
        Returns:
          rgb (H, W, 3) uint8, depth (H, W) float32 mm.
        """
        import trimesh

        for node in self._lights:
            self._scene.remove_node(node)
        self._lights = []
        for kind, colour, intensity, vector in lights:
            d = np.asarray(vector, np.float64)
            if kind == "point_at":
                pose = np.eye(4)
                pose[:3, 3] = d
                light = self._pr.PointLight(color=colour, intensity=intensity)
            else:
                d = d / np.linalg.norm(d)
                pose = _look_along(d)
                if kind == "directional":
                    light = self._pr.DirectionalLight(color=colour, intensity=intensity)
                elif kind == "point":
                    light = self._pr.PointLight(color=colour, intensity=intensity)
                    pose[:3, 3] = -d * 1000.0
                else:
                    raise ValueError("light kind must be 'directional', 'point' or 'point_at', "
                                     f"got {kind!r}")
            # The scene's world frame is the OpenCV camera frame: no axis flip for lights.
            node = self._pr.Node(light=light, matrix=pose)
            self._scene.add_node(node)
            self._lights.append(node)
        saved = {}
        for key, (metallic, roughness) in (materials or {}).items():
            for prim in self._models[key].mesh.primitives:
                m = prim.material
                saved.setdefault(key, []).append((m, m.metallicFactor, m.roughnessFactor))
                m.metallicFactor, m.roughnessFactor = float(metallic), float(roughness)
        prop_nodes = []
        for p in props:
            tm = trimesh.Trimesh(p.vertices, p.faces, process=False)
            prim = self._shaded_primitive(tm, p.vertex_colors, p.metallic, p.roughness, p.uv,
                                          p.texture)
            node = self._pr.Node(mesh=self._pr.Mesh([prim]), matrix=np.asarray(p.pose, np.float64))
            self._scene.add_node(node)
            prop_nodes.append(node)
        self._scene.ambient_light = np.asarray(ambient, np.float64)
        try:
            out = self._render(list(keys), list(poses), K, self._pr.RenderFlags.NONE, props)
        finally:
            self._scene.ambient_light = np.ones(3)
            for node in self._lights + prop_nodes:  # removed props are freed from the GPU
                self._scene.remove_node(node)
            self._lights = []
            for entries in saved.values():
                for m, metallic, roughness in entries:
                    m.metallicFactor, m.roughnessFactor = metallic, roughness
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
