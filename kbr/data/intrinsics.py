"""Per-sequence intrinsics of a SlowTV-layout root: known (``intrinsics.txt``) or marked unknown.

``kbr-slowtv build --intrinsics learned`` skips COLMAP. Such a sequence has no ``intrinsics.txt``
(a made-up K would train and evaluate silently wrong) but an ``intrinsics_unknown`` marker, so a
reader that predates the marker stops on the missing ``intrinsics.txt`` naming the file. The loaders
give such a sequence the K :data:`UNKNOWN_K`: NaN focal lengths and principal point, which only a
run that learns K (the pose network's intrinsics heads) may train on (``KBRModule.setup`` checks).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.io import atomic_write_text

INTRINSICS_FILE = "intrinsics.txt"
UNKNOWN_MARKER = "intrinsics_unknown"
UNKNOWN_NOTE = ("The camera intrinsics of this sequence are unknown (kbr-slowtv build --intrinsics learned): "
                "train with method.learn_K=true, whose pose network predicts K.\n")


def unknown_K() -> np.ndarray:
    """A 4x4 K whose fx, fy, cx, cy are NaN: any use of it as a camera is visible (NaN loss)."""
    K = np.eye(4)
    K[0, 0] = K[1, 1] = K[0, 2] = K[1, 2] = np.nan
    return K


def is_unknown_K(K: np.ndarray) -> bool:
    return not bool(np.isfinite(np.asarray(K)[:2, :3]).all())


def read_intrinsics(path: str | Path) -> np.ndarray:
    """A 4x4 (or 3x3) intrinsics text file -> 4x4 float64, validated."""
    path = Path(path)
    if not path.is_file():
        hint = ""
        if (path.parent / UNKNOWN_MARKER).is_file():
            hint = (f"; '{path.parent / UNKNOWN_MARKER}' says this sequence's intrinsics are unknown (built with "
                    "--intrinsics learned): train with method.learn_K=true")
        raise FileNotFoundError(f"missing intrinsics file '{path}' (expected a 4x4 matrix of floats){hint}")
    try:
        K = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise ValueError(f"malformed intrinsics file '{path}': {e}. Expected a 4x4 matrix of floats") from e
    if K.shape == (3, 3):
        K4 = np.eye(4)
        K4[:3, :3] = K
        K = K4
    if K.shape != (4, 4) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"malformed intrinsics file '{path}': got shape {K.shape} with values {K.ravel()[:6]}...; "
                         "expected a 4x4 matrix with positive fx (row 0) and fy (row 1)")
    return K


def sequence_intrinsics(seq_dir: str | Path) -> np.ndarray:
    """K of one sequence folder: ``intrinsics.txt`` when present, :func:`unknown_K` where the
    ``intrinsics_unknown`` marker stands instead; FileNotFoundError naming both when neither is there."""
    seq_dir = Path(seq_dir)
    if (seq_dir / INTRINSICS_FILE).is_file() or not (seq_dir / UNKNOWN_MARKER).is_file():
        return read_intrinsics(seq_dir / INTRINSICS_FILE)
    return unknown_K()


def mark_unknown(seq_dir: str | Path) -> Path:
    """Write the ``intrinsics_unknown`` marker of a sequence folder (atomically); an existing
    ``intrinsics.txt`` stays the sequence's K (a camera estimate beats none) and no marker is written."""
    seq_dir = Path(seq_dir)
    if (seq_dir / INTRINSICS_FILE).is_file():
        return seq_dir / INTRINSICS_FILE
    return atomic_write_text(seq_dir / UNKNOWN_MARKER, UNKNOWN_NOTE)


def has_intrinsics_state(seq_dir: str | Path) -> bool:
    """Whether a sequence folder says anything about its camera (``intrinsics.txt`` or the marker)."""
    seq_dir = Path(seq_dir)
    return (seq_dir / INTRINSICS_FILE).is_file() or (seq_dir / UNKNOWN_MARKER).is_file()
