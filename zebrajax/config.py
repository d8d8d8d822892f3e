"""Configs are Python files with ``get_config(arg=None)`` returning a locked ``ConfigDict``.

    cfg = config.load("experiments/ycbv.py", overrides=["num_steps=1000", "net.base_width=16"])

``base()`` holds every field with its default and a comment; experiment files change a few.
Overrides are ``key=value`` strings (dotted keys); the value is parsed to the type of the
existing field (bools accept true/false/1/0, tuples take comma-separated items) and a key that
does not exist is an error, never a silently added field.  A config file may also define
``sweep()`` yielding override dicts (used by ``zebrajax.sweep``).

Each section (``net``, ``loss``, ``pnp``, ``synthetic``) is passed whole into the dataclass it
configures, whose fields are exactly the section's keys; this file holds every default, once.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys

import ml_collections

from zebrajax import storage


OBJECTS_PER_NETWORK = ("one", "all")  # the values of objects_per_network
ADD_S_OBJECTS = ("paper", "models_info")  # the values of add_s_objects
OBJECT_SAMPLING = ("balanced", "proportional")  # the values of object_sampling
LOADERS = ("decode", "records")  # the values of loader
# the values of color_augmentation: ZebraPose's imgaug sequence, GDRNPP's (zebrajax.data.augment)
COLOR_AUGMENTATIONS = ("official", "strong")


def base() -> ml_collections.ConfigDict:
    """Every training field, with the official ZebraPose values as defaults."""
    c = ml_collections.ConfigDict()
    c.name = "zebrapose"  # a label for logs
    # ---- data
    c.dataset = "lmo"  # BOP short name (zebrajax.formats.bop.DATASETS): object ids, symmetric lists
    c.dataset_root = ""  # BOP dataset folder (holds models/, train_pbr/, ...)
    c.objects = (1,)  # obj ids; one network per object, trained in turn
    # "one": the paper's one network per object, each in {workdir}/obj_XXXXXX; "all": one
    # network for all of them (a shared encoder-decoder, one output head and one EMA histogram
    # per object, mixed-object batches), in {workdir}/all_objects.
    c.objects_per_network = "one"
    # With objects_per_network="all": "balanced" (each object equally often in the batches) or
    # "proportional" (every instance equally often: objects as often as they appear).
    c.object_sampling = "balanced"
    c.train_splits = ("train_real", "train_pbr")  # splits mixed in every batch
    c.split_batch = (8, 24)  # samples per batch from each split (sum = batch size)
    # surface encodings; "" -> {dataset_root}/zebrajax_codes; "{dataset_root}" in a value is
    # replaced by the effective dataset_root (also one set on the command line)
    c.codes_dir = ""
    c.labels_suffix = "_codes"  # code maps in {dataset_root}/{split}{labels_suffix}
    # Symmetric objects (symmetries in models_info.json) learn the code maps of their canonical
    # poses (the official v2 labels; zebrajax.surface.symmetry), kept in {labels_suffix}_sym.
    c.symmetry_aware_labels = False
    c.min_visib_fract = 0.2  # training samples need visib_fract > this
    c.test_split = "test"
    c.test_min_visib_fract = 0.1
    # Which objects ADD(-S) scores with ADD-S: "paper" (the ZebraPose paper's lists,
    # zebrajax.formats.bop.DATASETS[...].symmetric_obj_ids; compare with published numbers) or
    # "models_info" (every object with symmetries in models_eval/models_info.json: the choice
    # that matches symmetry_aware_labels, which trains such objects on canonical poses).
    c.add_s_objects = "paper"
    # Validation during training: every val_every steps the current network is scored (ADD(-S)
    # recall, GT boxes) on up to val_max_images images of val_split, and the best one is kept in
    # {workdir}/obj_XXXXXX/best (zebrajax.predict.load(..., which="best")).
    c.val_split = ""  # a split of dataset_root ("" = no validation)
    c.val_every = 0  # steps between validations (0 = never)
    c.val_max_images = 50
    c.input_size = 256  # network input (crop) size; the output is input_size / 2
    c.crop_method = "crop_square_resize"  # or "crop_resize" (the paper configs: aspect distorted)
    c.padding = 1.5  # box padding ratio
    c.zoom_in = True  # dynamic zoom-in (scale U[zoom_scale], shift U[-zoom_shift, zoom_shift])
    c.zoom_scale = (0.75, 1.25)  # the official aug_Bbox; times padding = the crop / box size
    c.zoom_shift = 0.25  # fraction of the box's width / height
    c.augment_color = True  # the reference's colour augmentation (p = 0.8)
    # which one: "official" (ZebraPose's imgaug sequence) or "strong" (GDRNPP's AugCosyAAEGray:
    # PIL-like brightness 0.1-6, contrast 0.2-50, saturation 0-20, sharpness 0-50, grayscale,
    # noise, ... in a random order, p 0.8; zebrajax.data.augment.StrongParams), on the host
    c.color_augmentation = "official"
    # GDRNPP's background replacement: with probability train_background_p everything outside
    # the object's visible mask becomes a random window of a photo of train_backgrounds (a
    # folder, read when drawn, or "skimage"), before the colour augmentation
    c.train_backgrounds = ""
    c.train_background_p = 0.0
    # True: that augmentation runs in the jitted step on the crops (zebrajax.training.color), so
    # the host loader only reads and warps; False: on the host, on the full image (the official).
    c.augment_on_device = False
    c.input_bgr = False  # True: feed BGR like the official code (only for official weights)
    c.num_workers = 4  # loader worker processes (0 = in the main process)
    # Decoded training samples kept in memory per worker (MB, 0 = none): decoding is most of a
    # sample's cost, so small datasets read many times (the quick start) load ~20x faster.
    c.loader_cache_mb = 0
    # "decode": every sample decodes its image, masks and code map; "records": each instance's
    # neighbourhood is decoded once into a memory-mapped store (zebrajax.data.records, built
    # before training, resumable) and a sample is a read, the augmentation and a warp.
    c.loader = "decode"
    c.prepare_labels = True  # encode the models and render missing code maps before training
    # ---- synthetic data (zebrajax.synthesize), made in dataset_root before training when
    # images > 0: training from a CAD model alone.
    c.synthetic = ml_collections.ConfigDict()
    c.synthetic.models = ""  # BOP models folder of the objects ("" with demo=True: built-in)
    c.synthetic.demo = False  # use the built-in demo objects
    c.synthetic.images = 0  # training images to synthesize (0 = none)
    c.synthetic.test_images = 0  # held-out images (split test_split)
    c.synthetic.val_images = 0  # validation images (split val_split), another seed
    c.synthetic.width = 640
    c.synthetic.height = 480
    c.synthetic.K = ()  # 9 floats; () = LM-O's focal lengths scaled to the width, centred
    c.synthetic.min_objects = 3
    c.synthetic.max_objects = 6
    c.synthetic.min_size = 0.2  # object diameter in the image / min(width, height)
    c.synthetic.max_size = 0.55
    c.synthetic.spread = 0.15  # std of object centres around the image centre / image size
    c.synthetic.workers = 1  # rendering processes (the images do not depend on it)
    c.synthetic.backgrounds = ""  # "" procedural only; a folder of images; or "skimage"
    c.synthetic.views = "sphere"  # "sphere" (uniform rotations), "upper" (upright objects) or
    # "table" (table-top scenes, zebrajax.rendering.scenes; min_size, max_size and spread unused)
    c.synthetic.distance = (500.0, 1300.0)  # table: camera to the point looked at, mm
    c.synthetic.elevation = (10.0, 85.0)  # table: camera elevation, deg
    c.synthetic.table_radius = 250.0  # table: objects stand within this radius, mm
    c.synthetic.tilt = 10.0  # table: objects lean by up to this many degrees
    c.synthetic.distractors = 0  # table: up to this many random textured primitives
    c.synthetic.occluders = 0  # table: up to this many primitives in front of an object
    c.synthetic.random_materials = False  # per-image metallic / roughness of each surface
    c.synthetic.camera_effects = False  # white balance, exposure, blur, noise, JPEG
    # table: light the scene as a camera records it: fill light relative to the direct light,
    # auto exposure and auto white balance on the lights (scenes.camera_exposure, issue 44)
    c.synthetic.camera_exposure = False
    c.synthetic.rgb_format = "jpg"  # or "png"
    c.synthetic.jpg_quality = 95
    c.synthetic.images_per_scene = 1000  # images per BOP scene folder
    # ---- network
    c.net = ml_collections.ConfigDict()
    c.net.bits = 16  # code length d
    c.net.radix = 2  # 2, 4, 16 or 256 (radix ablation)
    c.net.base_width = 64  # 64 = ResNet-34 widths
    c.net.blocks = (3, 4, 6, 3)  # layer1, layer2, layer4, layer5 blocks
    c.net.decoder_width = 0  # upsampling blocks' width; 0 = 4 x base_width (the paper's)
    c.net.aspp_rates = (6, 12, 18)  # ASPP dilations at output stride 8 (the paper's, for 256 px)
    # How convolutions are computed (the same values, to float rounding): "auto" = "cpu" on the
    # CPU backend, else "xla"; "cpu" = zebrajax.model.cpu_conv (XLA's forward, backward as
    # matrix products: XLA:CPU's own kernel gradients are 2-1000x slower); "xla" = XLA's own.
    c.net.conv_impl = "auto"
    # Encoder: "resnet34" (the paper's), "efficientnet_b4" (the official BOP'22 network:
    # torchvision's B4 features[0:4] + new stride-1 stages 4-7 + 1x1 to 448) or
    # "efficientnet_lite0" (ImageNet weights from the zebrajax[lite0] extra; a CPU encoder).
    c.net.encoder = "resnet34"
    # EfficientNet stages 4-7, run at stride 1: "new" (the official: new weights, no dilation)
    # or "imagenet" (dilated so backbone_weights' stages 4-7 fit and are loaded too).
    c.net.tail = "new"
    # How many of stages 4-7 the EfficientNet tail keeps (4 = the official); the later stages,
    # the widest (1,152 expanded channels in Lite0), cost most of a CPU step.
    c.net.tail_stages = 4
    # Compute dtype: "float32", or "bfloat16" (mixed precision, as Flax's ImageNet example:
    # convolutions, matrix products and activations in bfloat16; parameters, BatchNorm
    # statistics, the loss, the EMA histogram and Adam in float32; checkpoints float32).
    # With bfloat16, conv_impl "auto" picks XLA's convolutions (cpu_conv is float32's).
    c.net.dtype = "float32"
    # ImageNet weights for the encoder's first stages (ResNet-34: stem/layer1/layer2;
    # EfficientNet: stem + stages 1-3, + 4-7 with net.tail="imagenet"): "" = random init,
    # "torchvision" = the official file (downloaded once, hash-checked; the paper configs),
    # "package" = Lite0's file from the zebrajax[lite0] extra, or a path to a file.
    c.backbone_weights = ""
    # ---- loss
    c.loss = ml_collections.ConfigDict()
    c.loss.hist_weighting = True  # hierarchical (histogram-weighted) BCE; False = plain BCE
    c.loss.sharpness = 3.0  # s in exp(s min(H, c - H)); paper: 0.5
    c.loss.center = 0.51  # c; paper: 0.5
    c.loss.ema = 0.05  # lambda of the histogram EMA
    c.loss.code_weight = 3.0  # alpha
    c.loss.masked_mean = False  # False: mean over all pixels, as the official code
    c.loss.mask_target = "visible"  # or "full"
    # "l1" (official: L1 on the sigmoid; its gradient vanishes on a saturated empty mask) or
    # "bce" (binary cross-entropy on the mask logit: no such fixed point; zebrajax.model.losses)
    c.loss.mask_loss = "l1"
    # ---- pose solver (zebrajax.pose.pnp.SolverConfig; evaluate --solver overrides the name)
    c.pnp = ml_collections.ConfigDict()
    c.pnp.solver = "ransac_epnp"  # "ransac_epnp" (the paper's), "magsac" or "gc_ransac"
    c.pnp.threshold = 2.0  # reprojection inlier threshold (the paper: 2 px)
    c.pnp.threshold_units = "image"  # "image" px, or "output" cells (scaled by each ROI's crop)
    c.pnp.iterations = 150  # RANSAC iterations (USAC: maximum)
    c.pnp.confidence = 0.99
    c.pnp.min_points = 6  # fewer correspondences -> no pose
    # Extra fit on the inliers after RANSAC: "none" (the official EPnP path: solvePnPRansac's
    # own EPnP on the inliers, nothing else), "lm" (Levenberg-Marquardt on the image-space
    # error) or "sqpnp" (OpenCV SQPnP on the object-space error), both opt-in.
    c.pnp.refine = "none"
    # The USAC solvers' (magsac, gc_ransac) generator state; OpenCV's classic RANSAC
    # (ransac_epnp) samples with its own fixed generator whatever the seed.
    c.pnp.seed = 0
    # ---- optimisation
    c.optim = ml_collections.ConfigDict()
    c.optim.learning_rate = 2e-4  # Adam peak learning rate (the paper: fixed 2e-4)
    c.optim.schedule = "constant"  # or "cosine": warm-up then cosine decay over num_steps
    c.optim.warmup_steps = 0  # linear warm-up steps of the cosine schedule
    c.optim.final_lr_fraction = 0.0  # cosine: final learning rate / peak
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999
    c.optim.eps = 1e-8
    # Learning rate of the layers loaded from backbone_weights / the rest's (0 = frozen; 1 = one
    # rate for all, the paper's); zebrajax.training.state.make_optimizer.
    c.optim.backbone_lr_scale = 1.0
    c.num_steps = 380_000
    c.seed = 0  # the network's initialisation and the batch order
    # The seed of the synthesized scenes and the surface encodings (-1 = seed): a training seed
    # can then change with the data fixed, as seed sweeps need.
    c.data_seed = -1
    # An empty predicted mask at a log step within collapse_window steps restarts the network
    # from another initialisation (zebrajax.training.loop), at most collapse_restarts times;
    # only with loss.mask_loss="l1" (with "bce" an empty mask recovers by itself).
    c.collapse_window = 500
    c.collapse_restarts = 3
    # ---- bookkeeping
    c.log_every = 50  # steps between log lines / TensorBoard points
    c.checkpoint_every = 1000
    c.keep_checkpoints = 3
    c.distributed = False  # jax.distributed.initialize() for multi-host runs
    return c


def _parse(value: str, current, key: str):
    if isinstance(current, bool):
        v = value.strip().lower()
        if v in ("true", "1", "yes"):
            return True
        if v in ("false", "0", "no"):
            return False
        raise ValueError(f"override {key}={value!r}: expected a bool")
    if isinstance(current, int):
        try:
            return int(value)
        except ValueError:
            raise ValueError(f"override {key}={value!r}: expected an int") from None
    if isinstance(current, float):
        try:
            return float(value)
        except ValueError:
            raise ValueError(f"override {key}={value!r}: expected a float") from None
    if isinstance(current, tuple):
        items = [s.strip() for s in value.strip("()[]").split(",") if s.strip()]
        proto = current[0] if current else ""
        return tuple(_parse(s, proto, key) for s in items)
    if isinstance(current, str):
        return value
    raise ValueError(f"override {key}: cannot set a field of type {type(current).__name__}")


def apply_overrides(cfg: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
    """Apply ``key=value`` strings or a {key: value} dict (dotted keys) to a config, in place."""
    items = overrides.items() if isinstance(overrides, dict) else [_split(o) for o in overrides]
    for key, value in items:
        node, parts = cfg, key.split(".")
        for p in parts[:-1]:
            if p not in node or not isinstance(node[p], ml_collections.ConfigDict):
                raise KeyError(f"unknown config key {key!r} (no section {p!r})")
            node = node[p]
        leaf = parts[-1]
        if leaf not in node:
            close = [k for k in node.keys() if k[:3] == leaf[:3]]
            raise KeyError(f"unknown config key {key!r}"
                           + (f"; did you mean {close}?" if close else ""))
        if isinstance(value, str):
            value = _parse(value, node[leaf], key)
        with node.unlocked():
            node[leaf] = value
    return cfg


def _split(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ValueError(f"override {item!r} must look like key=value")
    k, v = item.split("=", 1)
    return k.strip(), v


def import_file(path: str):
    """Import a Python file by path (without touching sys.path): experiment files share presets
    this way (``experiments/presets.py``)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"config file not found: {path}")
    name = "zebrajax_config_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def load_module(path: str):
    """Import a config file by path; it must define ``get_config(arg=None)``."""
    module = import_file(path)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{path}: a config file must define get_config(arg=None)")
    return module


def load(path: str, overrides=(), arg: str | None = None) -> ml_collections.ConfigDict:
    """Load ``path``'s ``get_config(arg)``, lock it, then apply ``overrides``."""
    module = load_module(path)
    cfg = module.get_config(arg) if arg is not None else module.get_config()
    if not isinstance(cfg, ml_collections.ConfigDict):
        raise ValueError(f"{path}: get_config() must return an ml_collections.ConfigDict")
    cfg.lock()
    apply_overrides(cfg, overrides)
    validate(cfg)
    return cfg


def restore(saved) -> ml_collections.ConfigDict:
    """A config saved with a checkpoint (its JSON dict) laid over :func:`base`, locked and
    validated.

    Fields added to zebrajax after the checkpoint was written keep their :func:`base` default
    (for the network fields: the paper's), so code reading a restored config never needs
    per-field fallbacks.  JSON lists become tuples where the field is a tuple.  A saved field
    this version does not know (a newer checkpoint) is an error that names it.
    """
    if isinstance(saved, ml_collections.ConfigDict):
        saved = saved.to_dict()
    saved = dict(saved)
    if "dtype" in saved:  # written before net.dtype (zebrajax <= 2026-12-22): the same field
        saved["net"] = {"dtype": saved.pop("dtype"), **dict(saved.get("net", {}))}
    c = base()
    _overlay(c, dict(saved), "")
    c.lock()
    validate(c)
    return c


def _overlay(node: ml_collections.ConfigDict, saved: dict, prefix: str) -> None:
    for k, v in saved.items():
        key = prefix + k
        if k not in node:
            raise KeyError(f"saved config field {key!r} is unknown to this zebrajax version "
                           "(was the checkpoint written by a newer one?)")
        cur = node[k]
        if isinstance(cur, ml_collections.ConfigDict):
            if not isinstance(v, dict):
                raise ValueError(f"saved config field {key!r} must be a section, got {v!r}")
            _overlay(cur, v, key + ".")
            continue
        if isinstance(cur, tuple):
            if not isinstance(v, (list, tuple)):
                raise ValueError(f"saved config field {key!r} must be a list, got {v!r}")
            proto = type(cur[0]) if cur else None
            v = tuple(float(x) if proto is float and isinstance(x, int) else x for x in v)
        elif isinstance(cur, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        try:
            node[k] = v
        except TypeError as e:
            raise ValueError(f"saved config field {key!r} = {v!r}: {e}") from None


def validate(cfg: ml_collections.ConfigDict) -> None:
    """Cross-field checks of the fields no dataclass owns, with messages that name the field.

    A section's own values are checked where it is used, once: ``net`` by
    ``zebrajax.model.network.NetConfig``, ``loss`` by ``zebrajax.model.losses.LossConfig``,
    ``pnp`` by ``zebrajax.pose.pnp.SolverConfig``, ``synthetic`` by
    ``zebrajax.rendering.synthesis.SynthConfig``, ``crop_method`` by ``zebrajax.data.crops``.
    """
    if len(cfg.train_splits) != len(cfg.split_batch):
        raise ValueError(f"train_splits {cfg.train_splits} and split_batch {cfg.split_batch} "
                         "must have the same length")
    if any(b < 0 for b in cfg.split_batch) or sum(cfg.split_batch) < 1:
        raise ValueError(f"split_batch {cfg.split_batch} must be >= 0 and sum to >= 1")
    if cfg.input_size % 16:
        raise ValueError(f"input_size {cfg.input_size} must be a multiple of 16")
    if not cfg.objects:
        raise ValueError("objects must list at least one obj id")
    if len(set(int(o) for o in cfg.objects)) != len(cfg.objects):
        raise ValueError(f"objects lists an obj id twice: {tuple(cfg.objects)}")
    if cfg.get("add_s_objects", "paper") not in ADD_S_OBJECTS:
        raise ValueError(f"add_s_objects must be one of {ADD_S_OBJECTS}, got "
                         f"{cfg.add_s_objects!r}")
    if cfg.objects_per_network not in OBJECTS_PER_NETWORK:
        raise ValueError(f"objects_per_network must be one of {OBJECTS_PER_NETWORK}, got "
                         f"{cfg.objects_per_network!r}")
    if cfg.object_sampling not in OBJECT_SAMPLING:
        raise ValueError(f"object_sampling must be one of {OBJECT_SAMPLING}, got "
                         f"{cfg.object_sampling!r}")
    if cfg.get("loader", "decode") not in LOADERS:
        raise ValueError(f"loader must be one of {LOADERS}, got {cfg.loader!r}")
    kind = cfg.get("color_augmentation", "official")
    if kind not in COLOR_AUGMENTATIONS:
        raise ValueError(f"color_augmentation must be one of {COLOR_AUGMENTATIONS}, got {kind!r}")
    if kind != "official" and cfg.augment_on_device:
        raise ValueError(f"color_augmentation={kind!r} runs on the host: set "
                         "augment_on_device=False")
    p_bg = float(cfg.get("train_background_p", 0.0))
    if not 0.0 <= p_bg <= 1.0:
        raise ValueError(f"train_background_p must lie in [0, 1], got {p_bg}")
    if p_bg > 0 and not cfg.get("train_backgrounds", ""):
        raise ValueError(f"train_background_p={p_bg} needs train_backgrounds (a folder of "
                         "photos, 'skimage' or 'ufoai')")
    data_seed(cfg)


def data_seed(cfg) -> int:
    """The seed of the synthesized scenes and of the surface encodings: ``data_seed``, or
    ``seed`` where it is -1 (the default, as before ``data_seed`` existed)."""
    d = int(cfg.get("data_seed", -1))
    if d < -1:
        raise ValueError(f"data_seed must be >= 0 or -1 (= seed), got {d}")
    return int(cfg.seed) if d == -1 else d


def batch_size(cfg) -> int:
    return int(sum(cfg.split_batch))


# What the command-line tools report as one "error: ..." line (exit status 2) instead of a
# traceback: a bad value, a missing or existing file, a missing optional package.
# errors a command reports as one line (no traceback): bad input, a folder another process
# writes to, a full disk
USER_ERRORS = (KeyError, ValueError, FileNotFoundError, FileExistsError, ImportError,
               storage.FolderLocked, storage.DiskFull)


def checkpoint_arg(value: str) -> str | int:
    """A ``--checkpoint`` value: "auto", "best", "last" or a step number (an int)."""
    if value in ("auto", "best", "last"):
        return value
    if value.isdigit():
        return int(value)
    raise argparse.ArgumentTypeError(f"expected auto, best, last or a step number, got {value!r}")


def cli_error(e: BaseException, code: int = 2) -> int:
    """Print a user error on stderr: one ``error: ...`` line (the bad thing and the fix), and
    any detail the message carries after a newline indented below it; returns the exit
    status."""
    msg = str(e.args[0] if isinstance(e, KeyError) and e.args else e)
    first, *detail = msg.split("\n")
    print(f"error: {first}", file=sys.stderr)
    for line in detail:
        print(f"  {line}", file=sys.stderr)
    return code

