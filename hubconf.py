"""torch.hub entry points of kbr (the library is kbr.hub; this file only names them).

    model = torch.hub.load("<owner>/kbr", "kbr", ckpt="kbr.ckpt")          # = kbr.load_model("kbr.ckpt")
    predict = torch.hub.load("<owner>/kbr", "kbr_predict", ckpt="kbr.ckpt")
    depth = predict("street.jpg")                                         # (H, W) float32

``ckpt`` is a kbr or official KBR checkpoint: a local path, or an http(s) URL downloaded once into
torch.hub's cache. From a checkout: ``torch.hub.load(".", "kbr", ckpt=..., source="local")``.
"""
# Checked by torch.hub before anything is imported: what `pip install kbr` would bring (its
# import names, not the distributions': PIL is pillow, cv2 opencv-python-headless, hydra hydra-core).
dependencies = ["torch", "numpy", "timm", "PIL", "cv2", "omegaconf", "hydra", "yaml"]

from kbr.hub import kbr, kbr_predict  # noqa: E402,F401 - the entry points

__all__ = ["kbr", "kbr_predict"]
