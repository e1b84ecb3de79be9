"""Depth from a checkpoint on one's own images and videos (the library behind ``kbr-predict``).

- :func:`load_model` reads a kbr or official KBR checkpoint (:mod:`kbr.checkpoints`) into a
  :class:`KBRModel`, a plain ``nn.Module`` usable without Lightning (:mod:`.model`);
- preprocessing is the official quickstart's: the float image in [0, 1] resized with
  ``F.interpolate(bilinear, align_corners=False)`` (no antialiasing) to :func:`network_shape`, and
  the finest sigmoid disparity resized back the same way to the image's own size;
- :func:`run` predicts a list of inputs (images, folders of images, videos: :mod:`.inputs`) and
  writes, per image, ``<name>.npy`` (the sigmoid disparity), ``<name>.png`` (turbo), optionally depth
  (``.npy`` and a 16-bit PNG), metric alignment (:mod:`.align`) and a coloured point cloud (``.ply``,
  with intrinsics from :mod:`.intrinsics`) (:mod:`.writers`, :mod:`.runner`).
"""
from kbr.predict.align import AlignSpec, median_scale, parse_align
from kbr.predict.inputs import IMAGE_EXTS, VIDEO_EXTS, InputError, read_rgb
from kbr.predict.intrinsics import exif_intrinsics, parse_K
from kbr.predict.model import KBRModel, load_model, network_shape, to_network_input
from kbr.predict.runner import MIN_SIDE, PredictOptions, Predictor, RunReport, run
from kbr.predict.writers import DEPTH_PNG_SCALE, write_ply

__all__ = [
    "KBRModel", "load_model", "network_shape", "to_network_input", "read_rgb", "exif_intrinsics", "parse_K",
    "AlignSpec", "parse_align", "median_scale", "write_ply", "PredictOptions", "Predictor", "RunReport", "run",
    "InputError", "IMAGE_EXTS", "VIDEO_EXTS", "MIN_SIDE", "DEPTH_PNG_SCALE",
]
