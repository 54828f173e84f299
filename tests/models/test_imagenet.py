"""v2c_data.models.imagenet: the namer's EfficientNet-Lite0 runs as ONNX (OpenCV), the same network as in torch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

imagenet = pytest.importorskip("v2c_data.models.imagenet")
pytestmark = pytest.mark.skipif(not imagenet.available(), reason="EfficientNet-Lite0 not installed")
ROOT = Path(__file__).resolve().parents[2]


def photos() -> list[np.ndarray]:
    data = pytest.importorskip("skimage.data")
    return [data.coffee(), data.chelsea(), data.astronaut()[100:300, 150:330]]


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """A classifier that finds no ONNX file makes it at its first use, in the models folder."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    folder = tmp_path_factory.mktemp("models")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("V2C_MODELS_DIR", str(folder))
        classifier = imagenet.ImageNetClassifier()
        assert not classifier.path.exists()
        classifier.classify(photos()[:1])
    assert classifier.path == folder / imagenet.ONNX_FILE and classifier.path.is_file()
    assert not list(folder.glob("*.part"))  # the file appears whole, nothing half-written beside it
    return classifier.path


def test_the_onnx_model_gives_torch_s_probabilities_and_features(exported, monkeypatch):
    import torch

    monkeypatch.setenv("V2C_MODELS_DIR", str(exported.parent))
    probs, features = imagenet.ImageNetClassifier(batch_size=2).classify(photos())  # two batches
    model, _ = imagenet.torch_model("cpu")
    with torch.no_grad():
        batch = torch.from_numpy(imagenet.preprocess(photos()))
        want_features = model.extract_features(batch).mean((2, 3)).numpy()
        want_probs = torch.softmax(model(batch), 1).numpy()
    assert probs.shape == (3, 1000) and features.shape == (3, 1280)
    np.testing.assert_allclose(probs, want_probs, atol=1e-5)
    np.testing.assert_allclose(features, want_features, atol=1e-4)
    assert probs[0].argmax() in (504, 967, 968)  # coffee mug, espresso, cup
    np.testing.assert_allclose(probs.sum(1), 1, atol=1e-5)


def test_a_damaged_onnx_file_is_refused_naming_it_and_what_to_do(tmp_path, monkeypatch, exported):
    monkeypatch.setenv("V2C_MODELS_DIR", str(tmp_path))
    (tmp_path / imagenet.ONNX_FILE).write_bytes(exported.read_bytes()[: 1 << 20])  # cut short
    with pytest.raises(imagenet.ImageNetError, match=rf"{imagenet.ONNX_FILE}: not a readable ONNX model.*delete it"):
        imagenet.ImageNetClassifier().classify(photos()[:1])


def test_the_namer_names_crops_without_importing_torch(exported):
    child = (
        "import sys\n"
        "import numpy as np\n"
        "from v2c_data.pipeline.vlm import load_namer\n"
        "crop = np.full((60, 80, 3), 120, np.uint8)\n"
        "print(len(load_namer('imagenet').propose([crop])), 'torch' in sys.modules)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "V2C_MODELS_DIR": str(exported.parent)}
    done = subprocess.run([sys.executable, "-c", child], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["1", "False"]


def test_the_export_command_writes_the_model_where_it_is_told(tmp_path, exported):
    out = tmp_path / "lite0.onnx"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "v2c_data.models.imagenet", str(out)], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"wrote {out}" in done.stdout and out.stat().st_size == exported.stat().st_size
    bad = subprocess.run([sys.executable, "-m", "v2c_data.models.imagenet", "--what"], env=env,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "usage:" in bad.stderr


def test_without_the_file_or_onnx_to_make_it_the_namer_is_not_offered(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a))
    monkeypatch.setenv("V2C_MODELS_DIR", str(tmp_path))
    assert not imagenet.available()
    with pytest.raises(imagenet.ImageNetError, match="needs the onnx package"):
        imagenet.ImageNetClassifier()
    from v2c_data.pipeline.vlm import default_namer

    spec, line = default_namer()
    assert spec is None and "onnx==1.17.0" in line
