"""BOP dataset I/O and the table of per-dataset facts.

Everything is in millimetres, poses are model -> camera (p_cam = R p_model + t), K is the per-image
``cam_K`` (the BOP format: ``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json``).
Readers never skip silently: a missing or malformed file is a ``ValueError``
(``FileNotFoundError`` for missing files, which is one) that names the expected path.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import numpy as np

# --------------------------------------------------------------------------------------------
# Dataset facts.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """Facts about one BOP dataset.

    Attributes:
      name: BOP short name (the folder name).
      obj_ids: the dataset's object ids (BOP toolkit ``dataset_params``).
      symmetric_obj_ids: the list used for ADD(-S) in the ZebraPose paper
        (``common_dataset_info.py`` of the official code, PoseCNN's list for YCB-V).  Compare with
        published ZebraPose numbers with this one.
      bop_symmetric_obj_ids: the BOP toolkit's ``symmetric_obj_ids`` (its "ad" error).
      image_size: (width, height) of the test images.
      train_splits: BOP training splits that exist for the dataset.
      test_split: the BOP test split folder.
      image_modality: "rgb" or "gray" (ITODD).
      names: obj_id -> object name, where the dataset names them.
    """

    name: str
    obj_ids: tuple[int, ...]
    symmetric_obj_ids: tuple[int, ...]
    bop_symmetric_obj_ids: tuple[int, ...]
    image_size: tuple[int, int]
    train_splits: tuple[str, ...]
    test_split: str
    image_modality: str = "rgb"
    names: tuple[tuple[int, str], ...] = ()

    def name_of(self, obj_id: int) -> str:
        return dict(self.names).get(obj_id, f"obj_{obj_id:06d}")

    def is_symmetric(self, obj_id: int, which: str = "paper") -> bool:
        """Whether ADD(-S) uses ADI for ``obj_id``; ``which`` is "paper" or "bop"."""
        if which == "paper":
            return obj_id in self.symmetric_obj_ids
        if which == "bop":
            return obj_id in self.bop_symmetric_obj_ids
        raise ValueError(f"which must be 'paper' or 'bop', got {which!r}")


_LMO_NAMES = ((1, "ape"), (5, "can"), (6, "cat"), (8, "driller"), (9, "duck"), (10, "eggbox"),
              (11, "glue"), (12, "holepuncher"))
_YCBV_NAMES = tuple(enumerate((
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
    "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
    "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl",
    "025_mug", "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker",
    "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"), start=1))

DATASETS: dict[str, DatasetInfo] = {
    "lmo": DatasetInfo(
        "lmo", (1, 5, 6, 8, 9, 10, 11, 12),
        symmetric_obj_ids=(10, 11), bop_symmetric_obj_ids=(10, 11),
        image_size=(640, 480),
        # LM-O has no real training split in BOP; the paper's "train_real" holds the LM real
        # images of the 8 objects in BOP layout.
        train_splits=("train_pbr", "train_real"), test_split="test", names=_LMO_NAMES),
    "ycbv": DatasetInfo(
        "ycbv", tuple(range(1, 22)),
        # PoseCNN / ZebraPose list: not 18 (large_marker) nor 1, 14, although BOP marks them.
        symmetric_obj_ids=(13, 16, 19, 20, 21),
        bop_symmetric_obj_ids=(1, 13, 14, 16, 18, 19, 20, 21),
        image_size=(640, 480), train_splits=("train_real", "train_pbr", "train_synt"),
        test_split="test", names=_YCBV_NAMES),
    "tless": DatasetInfo(
        "tless", tuple(range(1, 31)),
        symmetric_obj_ids=tuple(range(1, 31)), bop_symmetric_obj_ids=tuple(range(1, 31)),
        image_size=(720, 540), train_splits=("train_pbr", "train_primesense"),
        test_split="test_primesense"),
    "tudl": DatasetInfo(
        "tudl", (1, 2, 3), symmetric_obj_ids=(), bop_symmetric_obj_ids=(),
        image_size=(640, 480), train_splits=("train_real", "train_pbr", "train_render"),
        test_split="test"),
    "icbin": DatasetInfo(
        "icbin", (1, 2), symmetric_obj_ids=(1,), bop_symmetric_obj_ids=(1,),
        image_size=(640, 480), train_splits=("train_pbr",), test_split="test"),
    "itodd": DatasetInfo(
        "itodd", tuple(range(1, 29)),
        # ZebraPose has no own ITODD list; the BOP toolkit's is used for both.
        symmetric_obj_ids=(2, 3, 4, 5, 7, 8, 9, 11, 12, 14, 17, 18, 19, 23, 24, 25, 27, 28),
        bop_symmetric_obj_ids=(2, 3, 4, 5, 7, 8, 9, 11, 12, 14, 17, 18, 19, 23, 24, 25, 27, 28),
        image_size=(1280, 960), train_splits=("train_pbr",), test_split="test",
        image_modality="gray"),
    "hb": DatasetInfo(
        "hb", tuple(range(1, 34)), symmetric_obj_ids=(10, 11, 14),
        bop_symmetric_obj_ids=(6, 10, 11, 12, 13, 14, 18, 24, 29),
        image_size=(640, 480), train_splits=("train_pbr",), test_split="test_primesense"),
    # zebrajax's built-in demo objects (zebrajax.surface.demo), for the quick start and tests.
    "demo": DatasetInfo(
        "demo", (1, 2, 3), symmetric_obj_ids=(), bop_symmetric_obj_ids=(), image_size=(640, 480),
        train_splits=("train_pbr",), test_split="test",
        names=((1, "lblock"), (2, "mug"), (3, "drill"))),
}


def dataset_info(name: str) -> DatasetInfo:
    """Facts for a BOP dataset short name (``lmo``, ``ycbv``, ``tless``, ...)."""
    try:
        return DATASETS[name]
    except KeyError:
        raise ValueError(f"unknown BOP dataset {name!r}; known: {sorted(DATASETS)}") from None


# --------------------------------------------------------------------------------------------
# Records.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ModelInfo:
    """One entry of ``models_info.json`` (mm)."""

    obj_id: int
    diameter: float
    bbox_min: np.ndarray  # (3,)
    bbox_size: np.ndarray  # (3,)
    symmetries_discrete: tuple[np.ndarray, ...] = ()  # each (4, 4), translation in mm
    symmetries_continuous: tuple[dict, ...] = ()  # {"axis": (3,), "offset": (3,)}

    @property
    def is_symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


@dataclasses.dataclass(frozen=True)
class Camera:
    """One entry of ``scene_camera.json``."""

    K: np.ndarray  # (3, 3) float64
    depth_scale: float = 1.0
    R_w2c: np.ndarray | None = None  # (3, 3)
    t_w2c: np.ndarray | None = None  # (3,) mm


@dataclasses.dataclass(frozen=True)
class GTInstance:
    """One entry of ``scene_gt.json``; its list position is the gt_id."""

    obj_id: int
    R: np.ndarray  # (3, 3) float64, model -> camera
    t: np.ndarray  # (3,) float64, mm


@dataclasses.dataclass(frozen=True)
class GTInfo:
    """One entry of ``scene_gt_info.json`` (boxes are [x, y, w, h] px)."""

    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


@dataclasses.dataclass(frozen=True)
class Target:
    """One entry of ``test_targets_bop19.json``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


# --------------------------------------------------------------------------------------------
# Readers.
# --------------------------------------------------------------------------------------------


def load_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; a missing or malformed file raises with the path in the message."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"expected BOP file not found: {path}")
    try:
        with open(path, encoding="utf-8-sig") as f:  # -sig: tolerate a BOM, as the toolkit does
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: malformed JSON ({e})") from e


def _floats(value, n: int, what: str, path: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {what} is not numeric: {value!r}") from e
    if arr.size != n:
        raise ValueError(f"{path}: {what} must have {n} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{path}: {what} has NaN or inf: {arr.tolist()}")
    return arr


def _int_key(key: str, path: str) -> int:
    try:
        return int(key)
    except ValueError:
        raise ValueError(f"{path}: key {key!r} is not an integer id") from None


def _field(entry: dict, name: str, where: str, path: str):
    if not isinstance(entry, dict) or name not in entry:
        raise ValueError(f"{path}: {where} has no field {name!r}")
    return entry[name]


def _keyed(path: str, key_name: str) -> list[tuple[int, object]]:
    """(int key, entry) of a JSON object keyed by ids (``key_name`` names them in errors)."""
    raw = load_json(path)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object keyed by {key_name}")
    return [(_int_key(key, path), entry) for key, entry in raw.items()]


def load_models_info(path: str | os.PathLike) -> dict[int, ModelInfo]:
    """Read ``models_info.json``: obj_id -> :class:`ModelInfo`."""
    path = os.fspath(path)
    out = {}
    for obj_id, entry in _keyed(path, "obj_id"):
        where = f"object {obj_id}"
        diameter = float(_field(entry, "diameter", where, path))
        if not diameter > 0:
            raise ValueError(f"{path}: {where} has diameter {diameter}, must be > 0")
        bmin = np.array([float(_field(entry, f"min_{a}", where, path)) for a in "xyz"])
        bsize = np.array([float(_field(entry, f"size_{a}", where, path)) for a in "xyz"])
        disc = tuple(
            _floats(s, 16, f"{where} symmetries_discrete[{i}]", path).reshape(4, 4)
            for i, s in enumerate(entry.get("symmetries_discrete", []))
        )
        cont = []
        for i, s in enumerate(entry.get("symmetries_continuous", [])):
            w = f"{where} symmetries_continuous[{i}]"
            axis = _floats(_field(s, "axis", w, path), 3, f"{w} axis", path)
            if not np.linalg.norm(axis) > 0:
                raise ValueError(f"{path}: {w} has a zero axis")
            offset = _floats(s.get("offset", [0, 0, 0]), 3, f"{w} offset", path)
            cont.append({"axis": axis, "offset": offset})
        out[obj_id] = ModelInfo(obj_id, diameter, bmin, bsize, disc, tuple(cont))
    return out


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a (not necessarily unit) axis, right-handed (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def symmetry_transforms(
    info: ModelInfo, max_sym_disc_step: float = 0.01
) -> list[dict[str, np.ndarray]]:
    """The object's symmetry set, as the BOP toolkit builds it
    (``misc.get_symmetry_transformations``).

    Discrete set: the identity plus each listed 4x4.  Each continuous symmetry is discretised into
    ``n = ceil(pi / max_sym_disc_step)`` rotations by ``k * 2 pi / n`` about its axis through its
    offset (``t = offset - R offset``).  With continuous symmetries every (discrete d, continuous c)
    pair gives ``R = R_c R_d``, ``t = R_c t_d + t_c``; k runs 0..n-1, so the identity is in
    every set (``tests/test_bop_toolkit.py`` compares the list with the toolkit's).

    Returns:
      list of {"R": (3, 3) float64, "t": (3, 1) float64 mm}, the toolkit's layout.
    """
    disc = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for m in info.symmetries_discrete:
        disc.append({"R": m[:3, :3].astype(np.float64),
                     "t": m[:3, 3].reshape(3, 1).astype(np.float64)})
    cont = []
    for sym in info.symmetries_continuous:
        n = int(math.ceil(math.pi / max_sym_disc_step))
        step = 2.0 * math.pi / n
        offset = np.asarray(sym["offset"], np.float64).reshape(3, 1)
        for k in range(n):
            R = _axis_angle(np.asarray(sym["axis"], np.float64), k * step)
            cont.append({"R": R, "t": offset - R @ offset})
    if not cont:
        return disc
    return [{"R": c["R"] @ d["R"], "t": c["R"] @ d["t"] + c["t"]} for d in disc for c in cont]


def symmetry_matrices(info: ModelInfo, max_sym_disc_step: float = 0.01) -> np.ndarray:
    """(S, 4, 4) float64 symmetry transforms (see :func:`symmetry_transforms`)."""
    syms = symmetry_transforms(info, max_sym_disc_step)
    out = np.tile(np.eye(4), (len(syms), 1, 1))
    for i, s in enumerate(syms):
        out[i, :3, :3] = s["R"]
        out[i, :3, 3] = s["t"][:, 0]
    return out


def load_camera(path: str | os.PathLike) -> dict:
    """Read a dataset-level ``camera[_TYPE].json``: K (3, 3), width, height, depth_scale."""
    path = os.fspath(path)
    raw = load_json(path)
    try:
        K = np.array([[raw["fx"], 0.0, raw["cx"]], [0.0, raw["fy"], raw["cy"]], [0.0, 0.0, 1.0]])
        return {"K": K, "width": int(raw["width"]), "height": int(raw["height"]),
                "depth_scale": float(raw.get("depth_scale", 1.0))}
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: missing camera field {e}") from e


def load_scene_camera(path: str | os.PathLike) -> dict[int, Camera]:
    """Read ``scene_camera.json``: im_id -> :class:`Camera`."""
    path = os.fspath(path)
    out = {}
    for im_id, entry in _keyed(path, "im_id"):
        where = f"image {im_id}"
        K = _floats(_field(entry, "cam_K", where, path), 9, f"{where} cam_K", path).reshape(3, 3)
        R = entry.get("cam_R_w2c")
        t = entry.get("cam_t_w2c")
        out[im_id] = Camera(
            K=K,
            depth_scale=float(entry.get("depth_scale", 1.0)),
            R_w2c=None if R is None else _floats(R, 9, f"{where} cam_R_w2c", path).reshape(3, 3),
            t_w2c=None if t is None else _floats(t, 3, f"{where} cam_t_w2c", path),
        )
    return out


def _per_instance(path: str | os.PathLike, parse) -> dict[int, list]:
    """A ``scene_gt``-style file (im_id -> list of instance entries) with every entry parsed by
    ``parse(entry, where, path)``; errors name the file, the image and the instance."""
    path = os.fspath(path)
    out = {}
    for im_id, entries in _keyed(path, "im_id"):
        if not isinstance(entries, list):
            raise ValueError(f"{path}: image {im_id} must hold a list of instances")
        out[im_id] = [parse(e, f"image {im_id} gt {gt_id}", path)
                      for gt_id, e in enumerate(entries)]
    return out


def _gt_instance(e: dict, where: str, path: str) -> GTInstance:
    R = _floats(_field(e, "cam_R_m2c", where, path), 9, f"{where} cam_R_m2c", path)
    t = _floats(_field(e, "cam_t_m2c", where, path), 3, f"{where} cam_t_m2c", path)
    return GTInstance(int(_field(e, "obj_id", where, path)), R.reshape(3, 3), t)


def _gt_info(e: dict, where: str, path: str) -> GTInfo:
    return GTInfo(
        bbox_obj=_floats(_field(e, "bbox_obj", where, path), 4, f"{where} bbox_obj", path),
        bbox_visib=_floats(_field(e, "bbox_visib", where, path), 4, f"{where} bbox_visib", path),
        px_count_all=int(_field(e, "px_count_all", where, path)),
        px_count_valid=int(e.get("px_count_valid", _field(e, "px_count_all", where, path))),
        px_count_visib=int(_field(e, "px_count_visib", where, path)),
        visib_fract=float(_field(e, "visib_fract", where, path)),
    )


def load_scene_gt(path: str | os.PathLike) -> dict[int, list[GTInstance]]:
    """Read ``scene_gt.json``: im_id -> list of :class:`GTInstance` (list index = gt_id)."""
    return _per_instance(path, _gt_instance)


def load_scene_gt_info(path: str | os.PathLike) -> dict[int, list[GTInfo]]:
    """Read ``scene_gt_info.json``: im_id -> list of :class:`GTInfo` (same order as scene_gt)."""
    return _per_instance(path, _gt_info)


def load_test_targets(path: str | os.PathLike) -> list[Target]:
    """Read ``test_targets_bop19.json`` (a list of {scene_id, im_id, obj_id, inst_count})."""
    path = os.fspath(path)
    raw = load_json(path)
    if not isinstance(raw, list):
        raise ValueError(f"{path}: expected a JSON list of targets")
    out = []
    for i, e in enumerate(raw):
        where = f"target {i}"
        out.append(Target(*(int(_field(e, k, where, path)) for k in
                            ("scene_id", "im_id", "obj_id", "inst_count"))))
    return out


def _truncated(path: str) -> str | None:
    """Why a PNG or JPEG file is cut short (no IEND chunk / end-of-image marker near its end),
    or None: OpenCV decodes such files without an error, the missing rows grey or black."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".png", ".jpg", ".jpeg"):
        return None
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - 4096))
        tail = f.read()
    if ext == ".png" and b"IEND" not in tail:
        return f"truncated PNG ({size} bytes, no IEND chunk at its end)"
    if ext != ".png" and b"\xff\xd9" not in tail:
        return f"truncated JPEG ({size} bytes, no end-of-image marker)"
    return None


def _imread(path: str, flags: int) -> np.ndarray:
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(f"expected image not found: {path}")
    why = _truncated(path)
    if why:
        raise ValueError(f"{path}: {why}; re-download or re-extract it")
    img = cv2.imread(path, flags)
    if img is None:
        raise ValueError(f"{path}: OpenCV cannot decode this image")
    return img


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Read an rgb or gray image (png/jpg/tif): (H, W, 3) uint8 RGB, or (H, W) for gray images."""
    import cv2

    path = os.fspath(path)
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.dtype == np.uint16:  # 16-bit images (e.g. some gray tif): scale to 8 bits
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.ndim == 3:
        img = img[:, :, ::-1].copy()  # BGR -> RGB
    return img


def load_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a BOP mask (0/255 png) as an (H, W) bool array."""
    import cv2

    img = _imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[:, :, 0]
    return img > 0


def load_depth(path: str | os.PathLike, depth_scale: float) -> np.ndarray:
    """Read a BOP depth image (16-bit png or tif) as (H, W) float32 mm (0 = no depth)."""
    import cv2

    path = os.fspath(path)
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise ValueError(f"{path}: a depth image must be single-channel, got shape {img.shape}")
    return img.astype(np.float32) * np.float32(depth_scale)


# --------------------------------------------------------------------------------------------
# Paths.
# --------------------------------------------------------------------------------------------


def scene_dir(root: str | os.PathLike, split: str, scene_id: int) -> str:
    return os.path.join(os.fspath(root), split, f"{scene_id:06d}")


def model_path(models_dir: str | os.PathLike, obj_id: int) -> str:
    return os.path.join(os.fspath(models_dir), f"obj_{obj_id:06d}.ply")


def mask_path(scene: str, im_id: int, gt_id: int, visib: bool) -> str:
    return os.path.join(scene, "mask_visib" if visib else "mask", f"{im_id:06d}_{gt_id:06d}.png")


def image_path(scene: str, im_id: int, modality: str = "rgb") -> str:
    """The image of ``im_id`` in ``scene/{rgb,gray}/`` with any of the BOP extensions."""
    folder = os.path.join(scene, modality)
    for ext in (".png", ".jpg", ".jpeg", ".tif", ".tiff"):
        p = os.path.join(folder, f"{im_id:06d}{ext}")
        if os.path.isfile(p):
            return p
    raise FileNotFoundError("expected image not found: "
                            f"{os.path.join(folder, f'{im_id:06d}')}.png|jpg|tif")


def list_scenes(root: str | os.PathLike, split: str) -> list[int]:
    """Scene ids under ``root/split`` (folders with 6-digit names)."""
    d = os.path.join(os.fspath(root), split)
    if not os.path.isdir(d):
        raise FileNotFoundError(f"expected BOP split folder not found: {d}")
    return sorted(int(n) for n in os.listdir(d) if len(n) == 6 and n.isdigit()
                  and os.path.isdir(os.path.join(d, n)))
