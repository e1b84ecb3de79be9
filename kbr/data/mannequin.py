"""Mannequin Challenge loader: ``<root>/<mode>/<seq>/<frame:05d>.jpg`` with per-sequence
``calibration.txt`` and, for the test set, COLMAP depth ``<frame:05d>.npy``.

``calibration.txt``: a first line ``n_imgs offset``, then six lines per frame (frame number
``offset + i``): the crop ``y_min y_max x_min x_max``, ``fx fy cx cy``, three rows of R and one of t.
Split lines are ``<seq> <stem>``; copies of the published splits ship with the package.
Hand-held video: support offsets 1..5.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.data.base import FrameError, VideoDataset

SPLITS_DIR = Path(__file__).resolve().parent / "splits" / "mannequin"


def read_calibration(path: str | Path) -> dict[str, dict]:
    """Per-frame {stem: {'K': 4x4, 'T': 4x4, 'shape': (h, w)}} from a calibration file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing Mannequin calibration file '{path}'")
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    try:
        n, offset = (int(v) for v in rows[0])
        if len(rows) - 1 != 6 * n:
            raise ValueError(f"expected 1 + 6 x {n} = {1 + 6 * n} lines, got {len(rows)}")
        out = {}
        for i in range(n):
            crop, intr, r0, r1, r2, t = rows[1 + 6 * i: 7 + 6 * i]
            y0, y1, x0, x1 = (int(v) for v in crop)
            fx, fy, cx, cy = (float(v) for v in intr)
            K = np.eye(4)
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx, cy
            T = np.eye(4)
            T[:3, :3] = np.array([r0, r1, r2], dtype=np.float64)
            T[:3, 3] = np.array(t, dtype=np.float64)
            out[f"{offset + i:05d}"] = {"K": K, "T": T, "shape": (y1 - y0, x1 - x0)}
    except (ValueError, IndexError) as e:
        raise ValueError(f"malformed Mannequin calibration file '{path}': {e}. Expected 'n_imgs offset' then "
                         "per frame: 'y_min y_max x_min x_max', 'fx fy cx cy', 3 rows of R, 1 row of t") from e
    return out


class MannequinDataset(VideoDataset):
    def __init__(self, root: str | Path, mode: str = "train", split_file: str | Path | None = None, **kwargs):
        kwargs.setdefault("max_offset", 5)
        super().__init__(name=kwargs.pop("name", f"mannequin[{mode}]"), mode=mode, **kwargs)
        self.root, self.mode = Path(root), mode
        if not (self.root / mode).is_dir():
            raise FileNotFoundError(
                f"Mannequin Challenge folder '{self.root / mode}' does not exist. Expected "
                "<root>/{train,val,test}/<seq>/<frame:05d>.jpg with <seq>/calibration.txt "
                "(frames extracted from the dataset's YouTube videos with its camera files)")
        self.split_file = Path(split_file) if split_file else SPLITS_DIR / f"{mode}_files.txt"
        if not self.split_file.is_file():
            raise FileNotFoundError(f"missing Mannequin split file '{self.split_file}'")
        self.items = self.read_split(self.split_file, self._parse_line, "<seq> <stem>")
        self._calib: dict[str, dict] = {}

    @staticmethod
    def _parse_line(parts: list[str]) -> tuple[str, str]:
        seq, stem = parts                   # exactly two fields
        return seq, f"{int(stem):05d}"

    def image_path(self, seq: str, stem: str) -> Path:
        return self.root / self.mode / seq / f"{stem}.jpg"

    def depth_path(self, seq: str, stem: str) -> Path:
        return self.root / self.mode / seq / f"{stem}.npy"

    def category(self, seq: str) -> str:
        return "natural"

    def calibration(self, seq: str) -> dict[str, dict]:
        if seq not in self._calib:   # parsed on first use, inside the worker
            self._calib[seq] = read_calibration(self.root / self.mode / seq / "calibration.txt")
        return self._calib[seq]

    def intrinsics(self, seq: str, stem: str) -> np.ndarray:
        try:
            calib = self.calibration(seq)
        except (ValueError, FileNotFoundError) as e:   # one bad sequence: logged, sample redrawn
            raise FrameError(str(e), source=str(self.root / self.mode / seq / "calibration.txt")) from e
        if stem not in calib:
            raise FrameError(f"frame {seq}/{stem} has no entry in its calibration.txt")
        return calib[stem]["K"]

    def load_eval(self, i: int) -> dict:
        from kbr.data.base import read_image

        seq, stem = self.items[i]
        p = self.depth_path(seq, stem)
        if not p.is_file():
            raise FileNotFoundError(f"no COLMAP depth '{p}' for Mannequin test frame {seq}/{stem}")
        return {"image": read_image(self.image_path(seq, stem)), "depth": np.load(p).astype(np.float32),
                "K": self.intrinsics(seq, stem).astype(np.float32), "seq": seq, "stem": stem}
