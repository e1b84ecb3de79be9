"""hubconf.py through torch.hub from this checkout: the same model as kbr.load_model, a one-image
predictor, URLs cached in torch.hub's folder, a failed download as one line."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import kbr
from kbr.hub import ImagePredictor, cached_checkpoint
from kbr.predict import KBRModel, network_shape, to_network_input
from test_checkpoints import small_kbr_checkpoint

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return small_kbr_checkpoint(tmp_path_factory.mktemp("ckpt") / "kbr-small.ckpt", seed=11)


def test_hub_load_is_kbr_load_model(ckpt):
    import importlib.util   # torch.hub.list/help read GitHub repositories only: the same listing, by hand

    spec = importlib.util.spec_from_file_location("hubconf", ROOT / "hubconf.py")
    hubconf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hubconf)
    entries = {f for f in dir(hubconf) if callable(getattr(hubconf, f)) and not f.startswith("_")}
    assert entries == {"kbr", "kbr_predict"} and "torch" in hubconf.dependencies
    assert "kbr.load_model" in hubconf.kbr.__doc__
    hub = torch.hub.load(str(ROOT), "kbr", ckpt=str(ckpt), source="local")
    ref = kbr.load_model(ckpt)
    assert type(hub).__name__ == "KBRModel" and not hub.training and hub.learn_K and hub.format == "kbr"
    x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.equal(hub(x), ref(x))
        assert torch.equal(hub.intrinsics(x[:1], x[1:]), ref.intrinsics(x[:1], x[1:]))


def test_hub_predictor_on_an_image(ckpt, tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (50, 75, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "img.png")
    predict = torch.hub.load(str(ROOT), "kbr_predict", ckpt=str(ckpt), source="local", width=96, height=96)
    model = kbr.load_model(ckpt, pose=False)
    x = to_network_input(rgb, network_shape(50, 75, 96, 96))[None]
    ref = model.to_depth(model.predict(x, (50, 75)))[0, 0].numpy()
    for image in (rgb, tmp_path / "img.png", str(tmp_path / "img.png")):
        depth = predict(image)
        assert depth.shape == (50, 75) and depth.dtype == np.float32 and np.array_equal(depth, ref)
    disp = ImagePredictor(model, depth=False, width=96, height=96)(rgb)
    assert np.abs(disp - model.predict(x, (50, 75))[0, 0].numpy()).max() == 0
    with pytest.raises(ValueError, match="exactly one of ckpt= .* and model="):
        torch.hub.load(str(ROOT), "kbr_predict", source="local")
    with pytest.raises(ValueError, match="RGB uint8"):
        predict(rgb.astype(np.float32))


def test_url_is_cached_in_the_hub_folder(ckpt, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    url = ckpt.as_uri()   # file:// goes through the same urllib download as http(s)://
    model = torch.hub.load(str(ROOT), "kbr", ckpt=url, source="local", progress=False)
    cached = tmp_path / "torch" / "hub" / "checkpoints" / ckpt.name
    assert isinstance(model, KBRModel) and cached.is_file() and model.path == cached
    assert cached_checkpoint(url) == cached   # second time: no download
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.equal(model(x), kbr.load_model(ckpt)(x))


def test_offline_download_is_one_clear_line(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    url = "http://127.0.0.1:9/kbr.ckpt"   # the discard port: refused at once, as without a network
    with pytest.raises(ConnectionError) as e:
        torch.hub.load(str(ROOT), "kbr", ckpt=url, source="local", progress=False)
    msg = str(e.value)
    assert "\n" not in msg and url in msg and "offline?" in msg and str(tmp_path / "torch") in msg
    assert not list((tmp_path / "torch").rglob("*.ckpt*"))
