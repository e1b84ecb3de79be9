"""What ``hubconf.py`` offers through ``torch.hub``: a checkpoint (a path or a URL) as ``kbr.load_model``'s
model, and a one-image predictor.

    model = torch.hub.load("<owner>/kbr", "kbr", ckpt="https://.../kbr.ckpt")     # a KBRModel, eval mode
    predict = torch.hub.load("<owner>/kbr", "kbr_predict", ckpt="kbr.ckpt")
    depth = predict("street.jpg")                                                # (H, W) float32 depth

URLs are downloaded once into torch.hub's cache (``torch.hub.get_dir()/checkpoints``, ``TORCH_HOME``),
the way ``torch.hub.load_state_dict_from_url`` caches weights; a failed download is one line naming
the URL and where the file could be put by hand.
"""
from __future__ import annotations

from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import torch

from kbr.predict import KBRModel, load_model, network_shape, read_rgb, to_network_input

__all__ = ["is_url", "cached_checkpoint", "kbr", "ImagePredictor", "kbr_predict"]


def is_url(ckpt: str | Path) -> bool:
    return isinstance(ckpt, str) and "://" in ckpt and urlparse(ckpt).scheme in ("http", "https", "file")


def cached_checkpoint(url: str, progress: bool = True, check_hash: bool = False) -> Path:
    """The local copy of ``url`` in torch.hub's cache, downloaded first if absent. ``check_hash``:
    the file name carries a SHA-256 prefix (``name-<hash>.ckpt``), as torch.hub's own weights."""
    name = Path(urlparse(url).path).name
    if not name:
        raise ValueError(f"checkpoint URL '{url}' names no file")
    dst = Path(torch.hub.get_dir()) / "checkpoints" / name
    if dst.is_file():
        return dst
    prefix = None
    if check_hash:
        from torch.hub import HASH_REGEX

        match = HASH_REGEX.search(name)
        prefix = match.group(1) if match else None
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        # Downloads to a temporary file beside dst and renames it: never a half-written cache entry.
        torch.hub.download_url_to_file(url, str(dst), hash_prefix=prefix, progress=progress)
    except (OSError, ValueError, RuntimeError) as e:   # URLError, timeouts: OSError; a hash mismatch: RuntimeError
        reason = getattr(e, "reason", None) or e
        raise ConnectionError(f"cannot download checkpoint '{url}' into '{dst.parent}' ({reason}); offline? "
                              f"copy the file to '{dst}' or pass its local path as ckpt=") from None
    return dst


def kbr(ckpt: str | Path, device: str | torch.device = "cpu", pose: bool = True, progress: bool = True,
        check_hash: bool = False) -> KBRModel:
    """A kbr or official KBR checkpoint (a path, or an http(s)/file URL cached by torch.hub) as a
    :class:`kbr.predict.KBRModel` in eval mode: exactly ``kbr.load_model(path, device, pose)``.
    ``model(images)`` maps (B, 3, h, w) in [0, 1], sides multiples of 32, to the finest sigmoid
    disparity; ``model.to_depth`` maps it to depth (0.1-100 for KBR)."""
    path = cached_checkpoint(ckpt, progress, check_hash) if is_url(ckpt) else Path(ckpt)
    return load_model(path, device=device, pose=pose)


class ImagePredictor:
    """One image (a path, or an RGB uint8 array (H, W, 3)) -> depth or sigmoid disparity (H, W)
    float32 at the image's own size, preprocessed as ``kbr-predict`` does (the official quickstart:
    landscape to ``width``, portrait to ``height``, sides rounded to multiples of 32, bilinear)."""

    def __init__(self, model: KBRModel, depth: bool = True, width: int = 640, height: int = 384):
        self.model, self.depth, self.width, self.height = model.eval(), bool(depth), int(width), int(height)

    @torch.no_grad()
    def __call__(self, image: str | Path | np.ndarray) -> np.ndarray:
        rgb = read_rgb(Path(image))[0] if isinstance(image, (str, Path)) else np.asarray(image)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"image must be an RGB uint8 array (H, W, 3), got {rgb.dtype} {rgb.shape}")
        shape = network_shape(*rgb.shape[:2], self.width, self.height)
        device = next(self.model.parameters()).device
        x = to_network_input(rgb, shape)[None].to(device)
        disp = self.model.predict(x, rgb.shape[:2])[0, 0]
        return (self.model.to_depth(disp) if self.depth else disp).cpu().numpy()


def kbr_predict(ckpt: str | Path | None = None, model: KBRModel | None = None, depth: bool = True,
                width: int = 640, height: int = 384, device: str | torch.device = "cpu",
                **kwargs) -> ImagePredictor:
    """An :class:`ImagePredictor` for ``model``, or for the checkpoint ``ckpt`` (a path or URL, as
    :func:`kbr`; ``kwargs`` go there): ``predict(image)`` -> (H, W) depth, or disparity with
    ``depth=False``."""
    if (ckpt is None) == (model is None):
        raise ValueError("kbr_predict: give exactly one of ckpt= (a checkpoint path or URL) and model=")
    if model is None:
        model = kbr(ckpt, device=device, pose=False, **kwargs)
    return ImagePredictor(model, depth, width, height)
