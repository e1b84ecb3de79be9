"""Submissions to the Monocular Depth Estimation Challenge (MDEC) on SYNS-Patches.

The challenge takes the file the official prediction export writes: ``pred.npz`` holding one
array ``pred`` of shape (N, h, w), the (scaled) disparities of the split's images in the order of
``splits/<split>_files.txt``, at the network resolution (the server upsamples and aligns them),
compressed with ``np.savez_compressed``. It is uploaded zipped: ``<name>.zip`` with ``pred.npz``
at its top level.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from kbr.io import atomic_output, temporary_path

# Images per split of the challenge dataset (test: the leaderboard; val: the development phase).
CHALLENGE_SPLITS = {"syns_test": 775, "syns_val": 400}


def check_challenge_predictions(pred: np.ndarray, dataset: str, expected: int | None = None) -> None:
    """One finite (h, w) disparity per image of the split (``expected``: the split's length, by
    default the published one)."""
    if dataset not in CHALLENGE_SPLITS:
        raise ValueError(f"MDEC submissions are on SYNS-Patches {sorted(CHALLENGE_SPLITS)}, not '{dataset}'")
    if pred.ndim != 3:
        raise ValueError(f"challenge predictions must be (N, h, w) disparities, got shape {pred.shape}")
    if expected is None:
        from kbr.config import SMOKE_EVAL_IMAGES, smoke_enabled

        expected = CHALLENGE_SPLITS[dataset]
        if smoke_enabled() and 1 <= len(pred) <= SMOKE_EVAL_IMAGES:
            # KBR_SMOKE=1 evaluates the first images of the split (all of a smaller one): the zip
            # checks the pipeline, it is no submission.
            expected = len(pred)
    if len(pred) != expected:
        raise ValueError(f"{dataset} has {expected} images in its split, the predictions {len(pred)}")
    bad = ~np.isfinite(pred).reshape(len(pred), -1).all(1)
    if bad.any():
        raise ValueError(f"challenge predictions have NaN/inf in {int(bad.sum())} images, e.g. index "
                         f"{np.flatnonzero(bad)[:5].tolist()}")


def write_challenge_submission(pred: np.ndarray, path: str | Path, dataset: str = "syns_test",
                               expected: int | None = None) -> Path:
    """Write ``path`` (.zip) holding ``pred.npz`` (key ``pred``, float32), atomically."""
    path = Path(path)
    if path.suffix != ".zip":
        raise ValueError(f"the submission file must be a .zip, got '{path}'")
    pred = np.asarray(pred)
    check_challenge_predictions(pred, dataset, expected)
    with atomic_output(path) as tmp:
        inner = temporary_path(path.with_name("pred.npz"))
        try:
            with open(inner, "wb") as f:
                np.savez_compressed(f, pred=pred.astype(np.float32, copy=False))
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
                zf.write(inner, arcname="pred.npz")    # already deflated inside
        finally:
            inner.unlink(missing_ok=True)
    return path
