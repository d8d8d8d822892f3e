"""backbone_weights: local paths, the torchvision download (a fake fetcher), the hash check."""

import hashlib

import pytest

from zebrajax import config
from zebrajax.model import weights


def _fake_fetcher(payload: bytes, calls: list):
    def fetch(url, path):
        calls.append(url)
        with open(path, "wb") as f:
            f.write(payload)
    return fetch


def test_paper_configs_start_from_imagenet():
    for name in ("lmo.py", "ycbv.py", "lmo_real_gpu.py"):
        assert config.load(f"experiments/{name}").backbone_weights == weights.TORCHVISION
    assert config.load("experiments/quickstart.py").backbone_weights == ""  # CPU: random


def test_torchvision_is_downloaded_once_and_checked(tmp_path, monkeypatch):
    payload = b"pretend resnet34 weights"
    monkeypatch.setattr(weights, "TORCHVISION_SHA256_PREFIX", hashlib.sha256(payload).hexdigest()[:8])
    calls = []
    fetch = _fake_fetcher(payload, calls)
    path = weights.resolve("torchvision", cache=str(tmp_path), fetch=fetch)
    assert path == str(tmp_path / weights.TORCHVISION_FILE) and open(path, "rb").read() == payload
    assert calls == [weights.TORCHVISION_URL]
    assert weights.resolve("torchvision", cache=str(tmp_path), fetch=fetch) == path
    assert len(calls) == 1  # cached
    assert not list(tmp_path.glob("*.part*"))


def test_a_corrupt_download_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(weights, "TORCHVISION_SHA256_PREFIX", "00000000")
    with pytest.raises(ValueError, match="SHA-256"):
        weights.resolve("torchvision", cache=str(tmp_path), fetch=_fake_fetcher(b"x", []))
    assert not (tmp_path / weights.TORCHVISION_FILE).exists()


def test_offline_names_the_file_and_the_way_out(tmp_path):
    def offline(url, path):
        raise OSError("Name or service not known")

    with pytest.raises(FileNotFoundError) as e:
        weights.resolve("torchvision", cache=str(tmp_path), fetch=offline)
    msg = str(e.value)
    assert weights.TORCHVISION_URL in msg and str(tmp_path / weights.TORCHVISION_FILE) in msg
    assert "backbone_weights=/path/to/" in msg


def test_local_paths(tmp_path):
    assert weights.resolve("") == ""
    f = tmp_path / "w.npz"
    f.write_bytes(b"")
    assert weights.resolve(str(f)) == str(f)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        weights.resolve(str(tmp_path / "nope.pth"))
