"""Where ``backbone_weights`` comes from: a local file, or torchvision's ImageNet ResNet-34.

``backbone_weights = "torchvision"`` (the paper configs) is the file the official code loads,
``resnet34-333f7ec4.pth`` from ``download.pytorch.org``: fetched once into the cache folder
(``$ZEBRAJAX_CACHE``, else ``$XDG_CACHE_HOME/zebrajax``, else ``~/.cache/zebrajax``) and checked,
as ``torch.hub`` checks it, against the SHA-256 prefix in its name.  Offline, the error names the
file, where to put it and how to pass a path instead.  Any other value is a path to a weight
file (:func:`zebrajax.model.backbone.read_state_dict` reads it).
"""

from __future__ import annotations

import os
import urllib.request

from zebrajax.surface.folder import file_sha256

TORCHVISION = "torchvision"
TORCHVISION_URL = "https://download.pytorch.org/models/resnet34-333f7ec4.pth"
TORCHVISION_FILE = "resnet34-333f7ec4.pth"
TORCHVISION_SHA256_PREFIX = "333f7ec4"


def cache_dir() -> str:
    if os.environ.get("ZEBRAJAX_CACHE"):
        return os.environ["ZEBRAJAX_CACHE"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "zebrajax")


def _urlretrieve(url: str, path: str) -> None:
    with urllib.request.urlopen(url, timeout=60) as r, open(path, "wb") as f:
        while chunk := r.read(1 << 20):
            f.write(chunk)


def resolve(spec: str, cache: str | None = None, fetch=_urlretrieve) -> str:
    """The local path of ``backbone_weights`` ``spec`` ("" stays ""): the file itself, or for
    ``"torchvision"`` the checked cached download (``fetch(url, path)`` downloads)."""
    if not spec:
        return ""
    if spec != TORCHVISION:
        if not os.path.isfile(spec):
            raise FileNotFoundError(f"backbone_weights file not found: {spec}")
        return spec
    path = os.path.join(cache or cache_dir(), TORCHVISION_FILE)
    if os.path.isfile(path):
        _check(path, "the cached file")
        return path
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.part{os.getpid()}"
    try:
        fetch(TORCHVISION_URL, tmp)
    except OSError as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise FileNotFoundError(
            f"backbone_weights='torchvision': cannot download {TORCHVISION_URL} ({e}). Put that "
            f"file at {path}, or pass its path: backbone_weights=/path/to/{TORCHVISION_FILE} "
            "(or backbone_weights='' to start from random weights)") from None
    _check(tmp, f"the download of {TORCHVISION_URL}")
    os.replace(tmp, path)
    return path


def _check(path: str, what: str) -> None:
    digest = file_sha256(path)
    if not digest.startswith(TORCHVISION_SHA256_PREFIX):
        bad = f"{path}.bad"
        os.replace(path, bad)
        raise ValueError(f"{what} has SHA-256 {digest[:16]}..., not the published "
                         f"{TORCHVISION_SHA256_PREFIX}...; moved it to {bad}. Download "
                         f"{TORCHVISION_URL} again or pass a path to backbone_weights")
