"""What a synthetic image shows: objects, their poses, props (a table, distractors), lights.

Three ways to pose the objects (``synthetic.views``):

- ``sphere``: uniformly random rotations, objects spread around a point of the image;
- ``upper``: each object seen from its upper hemisphere (elevation 15-85 deg), as if upright;
- ``table``: a table-top scene.  One camera looks at a point of a textured table plane from a
  distance in ``synthetic.distance`` (mm) and an elevation in ``synthetic.elevation`` (deg),
  any azimuth; the objects stand upright on the table (model +z up, any yaw, tilted by up to
  ``synthetic.tilt`` deg) at non-overlapping places, with up to ``synthetic.distractors``
  random textured primitives around them and up to ``synthetic.occluders`` primitives set
  between the camera and an object; 1-3 point lights above the table (colour temperature
  2,700-7,500 K, as linear light: :func:`zebrajax.rendering.photo.kelvin_linear`) and often a
  directional one.  These are the ranges a BOP dataset card gives
  (LM: objects at 346-1,500 mm, elevation 0-90 deg, any azimuth).

Functions take the generator they draw from, so an image is a pure function of (seed, index).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from zebrajax.rendering import photo
from zebrajax.rendering.renderer import Prop, pose_matrix
from zebrajax.surface.symmetry import axis_rotation

TABLE_HALF_SIZE = 1500.0  # mm: the table plane is 3 m x 3 m around the point looked at


def random_rotation(rng) -> np.ndarray:
    """Uniform on SO(3) (Shoemake's quaternion method)."""
    u1, u2, u3 = rng.random(3)
    q = np.array([np.sqrt(1 - u1) * np.sin(2 * np.pi * u2),
                  np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
                  np.sqrt(u1) * np.sin(2 * np.pi * u3), np.sqrt(u1) * np.cos(2 * np.pi * u3)])
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def upper_view_rotation(rng) -> np.ndarray:
    """Model -> camera rotation seen from the upper hemisphere of the model (z up): elevation
    U[15, 85] deg, azimuth U[0, 360), roll U[-15, 15] deg about the optical axis."""
    el = np.radians(rng.uniform(15, 85))
    az = rng.uniform(0, 2 * np.pi)
    roll = np.radians(rng.uniform(-15, 15))
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # to the camera
    z = -d  # the optical axis, in model coordinates
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image "down" is model -z (roughly)
    R = np.stack([x, y, z])  # rows: camera axes in model coordinates
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def sample_scene(rng, obj_ids: list[int], diameters: dict[int, float], cfg):
    """Objects and poses of one image: list of (obj_id, R (3, 3), t (3,) mm)."""
    K = cfg.intrinsics()
    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    replace = n > len(obj_ids)
    chosen = rng.choice(obj_ids, size=n, replace=replace)
    f = 0.5 * (K[0, 0] + K[1, 1])
    side = min(cfg.width, cfg.height)
    cu = cfg.width * rng.uniform(0.35, 0.65)
    cv = cfg.height * rng.uniform(0.35, 0.65)
    out = []
    for obj_id in chosen:
        size = rng.uniform(cfg.min_size, cfg.max_size) * side  # px
        z = f * diameters[int(obj_id)] / size
        u = cu + rng.normal(0, cfg.spread) * cfg.width
        v = cv + rng.normal(0, cfg.spread) * cfg.height
        x = (u - K[0, 2]) * z / K[0, 0]
        y = (v - K[1, 2]) * z / K[1, 1]
        R = upper_view_rotation(rng) if cfg.views == "upper" else random_rotation(rng)
        out.append((int(obj_id), R, np.array([x, y, z])))
    return out


def sample_lights(rng):
    lights = []
    for _ in range(int(rng.integers(1, 4))):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.3  # travelling into the scene, away from the camera
        tint = 1.0 - 0.35 * rng.random(3)
        kind = "directional" if rng.random() < 0.6 else "point"
        intensity = rng.uniform(1.5, 5.0) if kind == "directional" else rng.uniform(2e6, 8e6)
        lights.append((kind, tint, intensity, d))
    ambient = tuple(rng.uniform(0.1, 0.5) * (1.0 - 0.2 * rng.random(3)))
    return lights, ambient




# --------------------------------------------------------------------------------------------
# Table-top scenes.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Shape:
    """What table-top placement needs of a model: a subsample of its vertices (mm, model
    frame) and the radius of its footprint about the z axis."""

    points: np.ndarray  # (N, 3)
    radius: float

    @classmethod
    def of(cls, vertices: np.ndarray, max_points: int = 3000) -> "Shape":
        v = np.asarray(vertices, np.float64)
        if len(v) > max_points:
            v = v[np.random.default_rng(0).choice(len(v), max_points, replace=False)]
        return cls(v, float(np.hypot(v[:, 0], v[:, 1]).max()))


@dataclasses.dataclass(frozen=True)
class Scene:
    """One image's content: instances (obj_id, R, t) model -> camera (mm), props, lights and
    ambient light (``Renderer.render_rgb``'s arguments) and per-object materials."""

    instances: list
    props: tuple = ()
    lights: tuple = ()
    ambient: tuple = (0.3, 0.3, 0.3)
    materials: dict | None = None


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0):
    """World -> OpenCV camera (R (3, 3), t (3,)) of a camera at ``eye`` looking at ``target``,
    world z up (image "up" is world +z where possible), rolled by ``roll`` rad."""
    z = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:  # looking straight down
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = rot_z(roll) @ np.stack([x, y, z])
    return R, -R @ np.asarray(eye, np.float64)


def _primitive(rng, height: float, radius: float) -> trimesh.Trimesh:
    """A random box, cylinder, cone, sphere or capsule standing on z = 0, densely tessellated
    so that a texture can be painted on its vertices."""
    kind = int(rng.integers(5))
    if kind == 0:
        m = trimesh.creation.box(extents=(2 * radius, 2 * radius * rng.uniform(0.4, 1.0), height))
        for _ in range(4):
            m = m.subdivide()
    elif kind == 1:
        m = trimesh.creation.cylinder(radius=radius, height=height, sections=32).subdivide()
    elif kind == 2:
        m = trimesh.creation.cone(radius=radius, height=height, sections=32).subdivide()
        m.apply_translation((0, 0, height / 2))  # centred like the others
    elif kind == 3:
        m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        m.apply_scale((radius, radius, height / 2))
    else:
        r = min(radius, height / 2)
        m = trimesh.creation.capsule(height=max(height - 2 * r, 0.0), radius=r, count=(24, 24))
    m.apply_translation((0, 0, -m.bounds[0, 2]))
    return m


def _painted(rng, m: trimesh.Trimesh, natural) -> np.ndarray:
    """(N, 3) uint8 vertex colours: one flat colour, or a texture projected along a random axis."""
    if rng.random() < 0.4:
        return np.tile((rng.random(3) * 255).astype(np.uint8), (len(m.vertices), 1))
    tex = photo.surface_texture(rng, 128, natural)
    v = m.vertices
    scale = rng.uniform(40, 200)
    a = rng.normal(size=3)
    b = np.cross(a, rng.normal(size=3))
    uv = np.stack([v @ a / np.linalg.norm(a), v @ b / np.linalg.norm(b)], 1) / scale
    ij = np.floor((uv % 1.0) * 127).astype(int)
    return tex[ij[:, 1], ij[:, 0]]


def _prop(rng, m: trimesh.Trimesh, R_w: np.ndarray, t_w: np.ndarray, T_cw: np.ndarray,
          natural, materials: bool) -> Prop:
    metallic, roughness = (rng.uniform(0, 0.3), rng.uniform(0.3, 1.0)) if materials else (0.0, 0.8)
    return Prop(np.asarray(m.vertices), np.asarray(m.faces), T_cw @ pose_matrix(R_w, t_w),
                vertex_colors=_painted(rng, m, natural), metallic=metallic, roughness=roughness)


def _place(rng, placed: list, radius: float, area: float, center: np.ndarray, gap: float,
           tries: int = 40):
    """An (x, y) in the disc of radius ``area`` about ``center`` whose footprint keeps
    ``gap`` x the sum of radii from every placed one; None after ``tries``."""
    for _ in range(tries):
        r, a = area * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        xy = center[:2] + r * np.array([np.cos(a), np.sin(a)])
        if all(np.hypot(*(xy - q)) >= gap * (radius + rq) for q, rq in placed):
            return xy
    return None


def sample_table_scene(rng, obj_ids: list[int], shapes: dict, cfg, natural=()) -> Scene:
    """A table-top scene (see the module docstring); ``shapes`` {obj_id: :class:`Shape`}."""
    el = np.radians(rng.uniform(*cfg.elevation))
    az = rng.uniform(0, 2 * np.pi)
    dist = rng.uniform(*cfg.distance)
    center = np.array([rng.normal(0, 0.1 * cfg.table_radius),
                       rng.normal(0, 0.1 * cfg.table_radius), 0.0])
    eye = center + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    R_cw, t_cw = look_at(eye, center, np.radians(rng.uniform(-10, 10)))
    T_cw = pose_matrix(R_cw, t_cw)
    # Objects further than the half field of view at this distance would leave the image.
    half_fov = 0.5 * min(cfg.width / cfg.intrinsics()[0, 0], cfg.height / cfg.intrinsics()[1, 1])
    area = min(cfg.table_radius, 0.8 * dist * half_fov)

    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    chosen = rng.choice(obj_ids, size=n, replace=n > len(obj_ids))
    placed, instances, materials = [], [], {}
    for obj_id in chosen:
        shape = shapes[int(obj_id)]
        R_w = rot_z(rng.uniform(0, 2 * np.pi))
        if cfg.tilt > 0:
            R_w = axis_rotation([*rng.normal(size=2), 0.0],
                             np.radians(rng.uniform(0, cfg.tilt))) @ R_w
        xy = _place(rng, placed, 0.85 * shape.radius, area, center, 1.0)
        if xy is None:
            continue
        placed.append((xy, 0.85 * shape.radius))
        z = -float((shape.points @ R_w.T)[:, 2].min())  # resting on the table
        t_w = np.array([xy[0], xy[1], z])
        instances.append((int(obj_id), R_cw @ R_w, R_cw @ t_w + t_cw))
        if cfg.random_materials:
            materials[int(obj_id)] = (rng.uniform(0, 0.2), rng.uniform(0.35, 1.0))

    props = [_table(rng, center, T_cw, natural, cfg.random_materials)]
    for _ in range(int(rng.integers(0, cfg.distractors + 1))):
        radius, height = rng.uniform(15, 90), rng.uniform(20, 250)
        xy = _place(rng, placed, radius, 1.6 * area, center, 1.0)
        if xy is not None:
            placed.append((xy, radius))
            m = _primitive(rng, height, radius)
            props.append(_prop(rng, m, rot_z(rng.uniform(0, 2 * np.pi)), [*xy, 0.0], T_cw,
                               natural, cfg.random_materials))
    for _ in range(int(rng.integers(0, cfg.occluders + 1))):
        if not instances:
            break
        k = int(rng.integers(len(instances)))  # placed[:len(instances)] are the objects
        oxy, orad = placed[k]
        to_cam = eye[:2] - oxy
        to_cam /= max(np.linalg.norm(to_cam), 1e-6)
        radius = rng.uniform(15, 70)
        side = np.array([-to_cam[1], to_cam[0]]) * rng.uniform(-1, 1) * orad
        xy = oxy + to_cam * (orad + radius + rng.uniform(5, 150)) + side
        height = rng.uniform(0.3, 1.5) * 2 * orad
        m = _primitive(rng, height, radius)
        props.append(_prop(rng, m, rot_z(rng.uniform(0, 2 * np.pi)), [*xy, 0.0], T_cw,
                           natural, cfg.random_materials))

    lights, ambient = sample_table_lights(rng, R_cw, R_cw @ center + t_cw,
                                          camera=cfg.camera_exposure)
    return Scene(instances, tuple(props), tuple(lights), ambient, materials or None)


def sample_table_lights(rng, R_cw: np.ndarray, center_cam: np.ndarray,
                        light_colour=photo.kelvin_linear, camera: bool = False):
    """The lights of a table-top scene: 1-3 point lights 0.8-2.5 m above the table within
    1.5 m of the point looked at (colour temperature 2,700-7,500 K, intensity such that the
    irradiance at that point is 1.5-5 for any height), with p 0.6 a directional light from above
    (4,000-7,500 K, 0.5-3), and an ambient light (3,000-7,500 K) of 0.05-0.35; colours linear
    (:func:`photo.kelvin_linear`).  ``R_cw`` turns table (world, z up) directions into the
    camera frame and ``center_cam`` is the point looked at in camera coordinates (mm);
    ``light_colour`` maps a temperature (K) to the RGB given to the renderer.

    ``camera=True`` lights the scene as a camera records it (:func:`camera_exposure`): the
    ambient (fill) light is 10-60 % of the direct irradiance on the table at that point instead
    of an absolute level, and the camera's auto exposure and white balance are applied to the
    light colours and intensities (the same random draws either way).

    Returns ``(lights, ambient)`` as :meth:`Renderer.render_rgb` takes them."""
    lights, irradiance = [], []
    for _ in range(int(rng.integers(1, 4))):
        offset = np.array([rng.uniform(-1500, 1500), rng.uniform(-1500, 1500),
                           rng.uniform(800, 2500)])
        d2 = float(np.sum(offset ** 2))
        colour = light_colour(rng.uniform(2700, 7500))
        e = rng.uniform(1.5, 5.0)
        lights.append(("point_at", colour, e * d2, center_cam + R_cw @ offset))
        irradiance.append(e * offset[2] / np.sqrt(d2))  # on the table, at the point looked at
    if rng.random() < 0.6:
        d_w = np.array([*rng.normal(size=2) * 0.5, -1.0])
        e = rng.uniform(0.5, 3.0)
        lights.append(("directional", light_colour(rng.uniform(4000, 7500)), e, R_cw @ d_w))
        irradiance.append(e / np.linalg.norm(d_w))
    if not camera:
        ambient = tuple(rng.uniform(0.05, 0.35) * light_colour(rng.uniform(3000, 7500)))
        return lights, ambient
    fill = rng.uniform(0.1, 1.0)
    ambient_colour = light_colour(rng.uniform(3000, 7500))
    return camera_exposure(lights, irradiance, fill, ambient_colour)


AUTO_EXPOSURE_WHITE = 1.0  # metering for 18 % grey: a white surface facing up reads full scale


def camera_exposure(lights, irradiance, fill: float, ambient_colour,
                    white: float = AUTO_EXPOSURE_WHITE):
    """What a camera's auto exposure and auto white balance do to a scene, applied to its lights
    (the render is linear in them, so this equals gains on the raw image before clipping).

    Args:
      lights: (kind, colour (3,) linear, intensity, vector) tuples.
      irradiance: per light, the irradiance it gives a table-facing surface at the point looked
        at (intensity / d^2 x cosine for a point light, intensity x cosine for a directional one).
      fill: the ambient light's share of that direct irradiance (a white surface in shadow then
        reads ``fill`` x what it reads when directly lit).
      ambient_colour: (3,) linear.
      white: the linear level a white Lambertian surface facing up at that point is exposed to.

    White balance: the irradiance-weighted mean light colour becomes grey of its own luminance
    (Rec. 709 weights), so one light's colour cast is removed and mixed lights keep their
    differences.  Exposure: the shader's Lambertian term is albedo / pi x irradiance and its
    ambient term albedo x ambient, so the lights are scaled until a white surface at the point
    looked at reads ``white`` in every channel (luminance metering: a warm scene is not left
    darker by its colour).  Returns ``(lights, ambient)``.
    """
    irradiance = np.asarray(irradiance, np.float64)
    direct = float(irradiance.sum())
    ambient = fill * direct / np.pi * np.asarray(ambient_colour, np.float64)
    weights = np.concatenate([irradiance, [fill * direct]])
    colours = np.stack([np.asarray(c, np.float64) for _, c, _, _ in lights]
                       + [np.asarray(ambient_colour, np.float64)])
    mean = weights @ colours / weights.sum()
    luma = float(mean @ LUMA)
    gains = luma / np.maximum(mean, 1e-6)
    k = white / ((1.0 + fill) * direct / np.pi * luma)
    out = [(kind, np.asarray(c, np.float64) * gains, intensity * k, v)
           for kind, c, intensity, v in lights]
    return out, tuple(ambient * gains * k)


LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 luminance of linear RGB


def _table(rng, center, T_cw, natural, materials: bool) -> Prop:
    """The table top: a textured 3 m square at z = -0.5 mm (just under the resting objects),
    its (mirrored, seamless) texture repeated every 0.3-1.2 m."""
    s = TABLE_HALF_SIZE
    corners = np.array([[-s, -s], [s, -s], [s, s], [-s, s]]) + center[:2]
    vertices = np.concatenate([corners, np.full((4, 1), -0.5)], 1)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = (corners - center[:2]) / rng.uniform(300, 1200)
    metallic, roughness = (0.0, rng.uniform(0.4, 1.0)) if materials else (0.0, 0.8)
    tile = photo.surface_texture(rng, 256, natural)
    tile = np.concatenate([tile, tile[::-1]], 0)  # mirrored: the repeats have no seams
    tile = np.concatenate([tile, tile[:, ::-1]], 1)
    return Prop(vertices, faces, T_cw, uv=uv, texture=np.ascontiguousarray(tile),
                metallic=metallic, roughness=roughness)
