"""NYU Depth v2: the official 654 test images (Kinect depth, in-painted, of the labelled set).

Official files: ``<root>/nyu_depth_v2_labeled.mat`` (MATLAB v7.3 = HDF5; ``images`` 640x480x3xN
and ``depths`` 640x480xN as stored, i.e. transposed) and ``<root>/splits.mat`` (``testNdxs``,
1-based). K: the dataset toolbox's colour camera (fx 518.86, fy 519.47, cx 325.58, cy 253.74).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kbr.eval.datasets.base import EvalDataset, intrinsics_matrix, require_dir, require_file

HOW = ("Download nyu_depth_v2_labeled.mat (horatio.cs.nyu.edu/mit/silberman/nyu_depth_v2/) and "
       "splits.mat (the 'official train/test split' of the same page) into that folder.")
K_NYU = (518.8579, 519.4696, 325.5824, 253.7362)


class NyudEval(EvalDataset):
    name = "nyud"

    def __init__(self, root: str | Path, mode: str = "test"):
        super().__init__()
        self.root = require_dir(Path(root), self.name, "<root>/nyu_depth_v2_labeled.mat and <root>/splits.mat", HOW)
        self.mat = self.root / "nyu_depth_v2_labeled.mat"
        if not self.mat.is_file():
            raise FileNotFoundError(f"nyud: missing '{self.mat}'. {HOW}")
        from scipy.io import loadmat

        key = {"test": "testNdxs", "train": "trainNdxs"}[mode]
        splits = loadmat(require_file(self.root / "splits.mat", "NYUD split file"))
        if key not in splits:
            raise KeyError(f"'{self.root / 'splits.mat'}' has no '{key}' (keys: {[k for k in splits if not k.startswith('__')]})")
        self.items = [int(v) - 1 for v in np.asarray(splits[key]).ravel()]   # MATLAB indices are 1-based
        self._h5 = None

    def _file(self):
        if self._h5 is None:    # opened lazily, in the process that reads
            try:
                import h5py
            except ImportError as e:
                raise ImportError("reading nyu_depth_v2_labeled.mat needs h5py: pip install h5py") from e
            self._h5 = h5py.File(self.mat, "r")
        return self._h5

    def __getstate__(self):
        # An open HDF5 handle must not travel into dataloader workers: each opens its own.
        return {**self.__dict__, "_h5": None}

    def load_image(self, i: int) -> np.ndarray:
        return np.ascontiguousarray(self._file()["images"][self.items[i]].transpose(2, 1, 0))

    def load(self, i: int) -> dict:
        img = self.load_image(i)
        depth = np.ascontiguousarray(self._file()["depths"][self.items[i]].T).astype(np.float32)
        return {"image": img, "depth": depth, "K": intrinsics_matrix(*K_NYU), "name": f"{self.items[i] + 1:04d}"}
