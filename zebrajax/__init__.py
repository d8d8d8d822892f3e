"""zebrajax: ZebraPose (CVPR 2022) in JAX/Flax.

The package in five minutes.  Imports go one way, down this list (``tests/test_layout.py``
checks it): a module imports only from the layers above it in this list, never from its own
layer's other packages, and never inside a function.  Nothing is imported by ``import zebrajax``.

Below every layer:
  storage           every file write: atomic (``write_bytes/json/image``), one writer per
                    folder (``folder_lock``), a full disk as ``DiskFull`` naming folder and bytes

Layer 0, geometry and formats (NumPy; no jax):
  config            configs as data: ``base()`` holds every default, once; ``load(path,
                    overrides)``, ``restore(saved)``.  Sections go whole into their dataclasses.
  surface/          the object's surface and its codes
    codes           class ids <-> bit planes and radix digits
    meshes          mesh loading, validation, size checks, midpoint upsampling
    encoding        hierarchical balanced 2-means codes (``SurfaceEncoding``) and their .npz
    folder          a BOP models folder: find the meshes, encode them all
    official        the official ``Class_CorresPoint*.txt`` code table as an encoding
    symmetry        canonical poses of symmetric objects (symmetry-aware labels)
    demo            built-in demo objects generated in code
  formats/          files
    bop             BOP dataset I/O and per-dataset facts (objects, symmetries)
    codemap         lossless code-map PNGs, BOP masks
    detections      detection files (BOP'22 list, legacy dict), bad entries skipped by name
    results         the BOP results CSV (BOP19 submissions)

Layer 1, rendering (pyrender over EGL, headless):
  rendering/gl        the OpenGL platform and pyrender's fixes
  rendering/renderer  ``Renderer``: exact code maps, depth, shaded RGB
  rendering/annotate  masks and ``scene_gt_info`` as the BOP toolkit computes them
  rendering/labels    code maps (and missing masks) of a BOP split, resumable
  rendering/photo     backgrounds, textures, light colours, camera effects
  rendering/scenes    what an image shows: poses, table-top scenes, props, lights
  rendering/synthesis synthetic BOP scenes from CAD models (``SynthConfig``), resumable

Layer 2, data (grain; no jax):
  data/crops        boxes, crops as affine matrices, warps (training and inference share them)
  data/augment      the official colour augmentation
  data/transforms   grain transforms: raw sample -> network sample
  data/pipeline     indices, sources, the mixed-batch sampler, loaders
  data/records      instance windows decoded once into memory-mapped stores (loader="records")
  data/prepare      make a dataset ready: synthesize, encode, render labels

Layer 3, the model:
  model/network     the Flax encoder-decoder (``NetConfig``, ``ZebraPoseNet``, input normalisation)
  model/efficientnet the EfficientNet family (B4, Lite0): MBConv, stage table, classifier, encoder
  model/cpu_conv    convolutions whose backward pass is fast on XLA:CPU (``net.conv_impl="cpu"``):
                    kernel gradients as per-tap matrix products, depthwise convolutions
  model/losses      the mask loss (``loss.mask_loss``: "l1", the official, or "bce") + the
                    hierarchical BCE with the carried EMA histogram (``LossConfig``)
  model/checkpoint  a network's workdir: Orbax checkpoints (variables apart from optimizer state),
                    best/, encoding.npz
  model/interop     official tensor names and layouts <-> Flax
  model/official    official state dicts -> variables, checked key by key
  model/backbone    PyTorch weight files, the ImageNet encoders (ResNet-34, EfficientNet)
  model/pth         .pth files read without PyTorch (a restricted unpickler: tensors only)
  model/weights     where backbone_weights comes from: a path, torchvision's (downloaded) or a
                    package's (Lite0)

Layer 4, training and inference, side by side (neither imports the other):
  training/state    ``TrainState`` (params, BN statistics, Adam state, step, EMA histogram)
  training/step     the pure, jitted train step
  training/color    the official colour augmentation on the device, in the jitted step
                    (``augment_on_device``)
  training/loop     the resumable loop; validation is injected (``train_all``)
  training/resume   a resumed run's config against the saved one
  training/logger   metrics.jsonl + TensorBoard, process 0 only
  training/sharding data parallel over devices and hosts
  pose/pnp          2D-3D correspondences on device, OpenCV PnP through ``jax.pure_callback``
  pose/predictor    ``Predictor``: crops, network, lookup, PnP; ``load`` reads variables only
  pose/photos       pose a folder of photos (``python -m zebrajax.predict RUN --images ...``):
                    image ids, cameras, then poses.csv (BOP19), poses.json and overlays

Layer 5, evaluation:
  evaluation/metrics     ADD(-S), MSSD, MSPD, AUC
  evaluation/scoring     one object on a split: instances, boxes, errors, scores
  evaluation/matching    the BOP toolkit's per-threshold matching, recall and AR
  evaluation/stats       seed statistics of sweeps: mean, sd, t interval, paired difference
  evaluation/report      every object of a config; results.json/csv, pictures
  evaluation/validation  the validator of training that keeps best/
  evaluation/targets     which instances are scored (BOP19 targets, keyframes, all)
  evaluation/pictures, label_net (ground-truth codes in place of the network)

Layer 6, entry points (``python -m zebrajax.X``) and the public API:
  train, evaluate, sweep, encode, synthesize, render_labels, convert; ``predict`` (the
  inference API: ``predict.load(workdir).predict(image, K, boxes)``, and the command that poses
  a folder of photos).
"""

__version__ = "0.1.0"
