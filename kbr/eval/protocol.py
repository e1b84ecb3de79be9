"""The two evaluation protocols: ``official`` (default) and ``corrected``.

The published KBR numbers were produced by the official code. Where that code and ours would
give different numbers, ``protocol="official"`` does what the official code did and
``protocol="corrected"`` does what it meant to do. Each difference is one named behaviour, read by
one function (the table is the single list of them; docs/fidelity.md, "protocol="):

===================  =====================================  ==========================================
behaviour            official                               corrected                        read by
===================  =====================================  ==========================================
input_decode         images decoded with PIL                OpenCV, as training decodes       datasets.base.EvalDataset.read_rgb
input_resize         PIL bilinear (antialiased)             the training loader's resize      predict.resize_network_input
depth_range          disparity scaled with 0.1..100 m       the checkpoint's min/max depth    predict.prediction_depth_range
working_precision    float32 maps, float32 lsqr sums,       float64, relative singularity     align.fit_alignment
                     ``det <= 0`` singular test             test
eval_crop            Garg and NYU-D crops swapped           each crop on its own dataset      evaluate.crop_mask
dir_pixels           DirAcc/Dir(-)/Dir(+) over every pixel  valid pixels only                 edges.directional_errors
                     (invalid ground truth = "near")
edge_comp_guard      EdgeComp = 10 px unless a predicted    EdgeComp whenever the prediction  edges.edge_errors
                     edge lies within 10 px of a GT edge    has any edge
mean_keys            keys of the first image only           every key any image has           evaluate.mean_metrics
kitti_K              unrectified ``K_0X``                   ``P_rect_0X``                     datasets.kitti.read_kitti_calibration
nyud_index           each test frame's predecessor          the listed test frames            datasets.nyud.nyud_frame_index
                     (``testNdxs`` decremented twice)
ddad_projection      truncate to pixel, last point wins     round to pixel, nearest wins      datasets.ddad.project_to_depth
mc_K_scale           K rescaled from a fixed 1080x1920      K rescaled from the frame size    datasets.video.mannequin_K
syns_invalid_depth   NaN/inf kept as stored                 NaN/inf -> 0 (invalid)            datasets.syns.clean_depth
===================  =====================================  ==========================================

Targets, predictions and results of the two protocols never share a file: see ``protocol_path``.
"""
from __future__ import annotations

from pathlib import Path

OFFICIAL = "official"
CORRECTED = "corrected"
PROTOCOLS = (OFFICIAL, CORRECTED)


def check_protocol(protocol: str) -> str:
    """The protocol name, validated (errors name the value and the choices)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown evaluation protocol '{protocol}' (expected one of {list(PROTOCOLS)})")
    return protocol


def is_official(protocol: str) -> bool:
    return check_protocol(protocol) == OFFICIAL


def protocol_path(path: str | Path, protocol: str) -> Path:
    """Where a protocol's copy of a targets/predictions/results file lives.

    ``official`` keeps the published layout (``<dir>/<file>``); ``corrected`` appends ``_corrected``
    to the folder (``<dir>_corrected/<file>``), so ``kbr-aggregate``'s
    ``<variant>/<seed>/results/<dataset>_<ckpt>_<align>.yaml`` never picks up corrected numbers and
    the two protocols never overwrite each other's caches.
    """
    path = Path(path)
    if is_official(protocol):
        return path
    return path.parent.with_name(f"{path.parent.name}_{CORRECTED}") / path.name
