"""Monocular video datasets: target frame + (-k, +k) supports, resized in the worker.

``VideoDataset`` holds everything shared by the video loaders (support sampling, bounded redraws
on missing or unreadable frames, resizing with exact intrinsics, flip/jitter); subclasses only say
where frames live. File handles are never opened in ``__init__``: everything is read per item.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
import torch
from torch.utils.data import Dataset

from kbr.augment import ARParams, AspectRatioAug, PhotometricAug, sample_support_offset
from kbr.data.intrinsics import is_unknown_K, sequence_intrinsics
from kbr.data.intrinsics import read_intrinsics  # noqa: F401 - re-exported: its home before kbr.data.intrinsics
from kbr.geometry import check_convention, scale_intrinsics

log = logging.getLogger(__name__)
cv2.setNumThreads(0)  # workers already parallelise; OpenCV threads would oversubscribe the cores


class FrameError(RuntimeError):
    """A single frame could not be used (unreadable, damaged, inconsistent): the sample is redrawn.

    ``source`` names the file or shard chunk at fault: the loader warns once per source, so that
    a damaged chunk is named however many of its frames are drawn."""

    def __init__(self, message: str, source: str | None = None):
        super().__init__(message)
        self.source = source


class MissingSupport(FrameError):
    """The support frame ``k`` away does not exist (past a sequence's end, in a gap): routine, as in the
    official loaders; counted in ``train/redraws``, never warned about."""


REDUCED_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}


def read_image(path: str | Path, reduce: int = 1) -> np.ndarray:
    """RGB uint8 (H, W, 3); raises FrameError naming the file when it is missing or unreadable.

    ``reduce`` (2, 4, 8) decodes JPEGs at a fraction of their size directly in the DCT domain:
    about twice as fast as a full 720p decode (benchmarks/decode.py).
    """
    img = cv2.imread(str(path), REDUCED_FLAGS[reduce])
    if img is None:
        raise FrameError(f"unreadable or missing image '{path}'", source=str(path))
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_image(img: np.ndarray, shape: tuple[int, int] | None) -> tuple[np.ndarray, float, float]:
    """Resize to (h, w) as the official loaders do (PIL's bilinear filter, which widens with the
    downscale factor, i.e. antialiased); returns the image and the scale factors (sx, sy)."""
    if shape is None or tuple(img.shape[:2]) == tuple(shape):
        return img, 1.0, 1.0
    h, w = shape
    out = np.asarray(Image.fromarray(img).resize((w, h), resample=Image.Resampling.BILINEAR))
    return out, w / img.shape[1], h / img.shape[0]


def missing_files(paths: list[Path]) -> list[str]:
    """The paths absent on disk, with one directory listing per folder (fast on 100k-line splits)."""
    listing: dict[Path, set[str]] = {}
    missing = []
    for p in paths:
        if p.parent not in listing:
            listing[p.parent] = set(os.listdir(p.parent)) if p.parent.is_dir() else set()
        if p.name not in listing[p.parent]:
            missing.append(str(p))
    return missing


class VideoDataset(Dataset):
    """Base class. Subclasses fill ``self.items`` with (seq, stem) and implement the path hooks."""

    def __init__(self, shape: tuple[int, int] | None = (384, 640), portrait_shape: tuple[int, int] | None = None,
                 max_offset: int | dict[str, int] = 1, randomize_supports: bool = True,
                 augment: PhotometricAug | None = None, max_retries: int = 20, name: str = "video",
                 mode: str = "train", val_shape: tuple[int, int] | None = None,
                 val_portrait_shape: tuple[int, int] | None = None, convention: str = "official"):
        # Training frames load at ``shape`` (full resolution under the paper recipe, cropped and
        # resized by AR-Aug in the worker); validation and test frames at ``val_shape`` when given.
        if mode != "train" and val_shape is not None:
            shape, portrait_shape = val_shape, val_portrait_shape
        self.shape = tuple(shape) if shape is not None else None
        self.portrait_shape = tuple(portrait_shape) if portrait_shape is not None else None
        self.max_offset = max_offset
        self.randomize_supports = randomize_supports
        self.augment = augment or PhotometricAug(p_flip=0.0, p_jitter=0.0)
        self.max_retries = max_retries
        self.name = name
        self.convention = check_convention(convention)
        self.ar_aug: AspectRatioAug | None = None   # set by the datamodule; applies the sampler's draws
        self.items: list[tuple[str, str]] = []
        self.n_redraws = 0
        self.n_damaged = 0                 # redraws for a damaged frame (not a routine missing support)
        self._warned_sources: set[str] = set()
        self._native: dict[str, tuple[int, int]] = {}
        self._by_group: dict | None = None
        self._first_stem: dict[str, str] | None = None

    # --- hooks -------------------------------------------------------------------------------
    def image_path(self, seq: str, stem: str) -> Path:
        raise NotImplementedError

    def read_frame(self, seq: str, stem: str, reduce: int = 1) -> np.ndarray:
        """RGB uint8 (H, W, 3) of one frame; FrameError when it cannot be used. Files by default;
        kbr.data.shards reads the same bytes from chunked shards instead."""
        return read_image(self.image_path(seq, stem), reduce)

    def has_frame(self, seq: str, stem: str) -> bool:
        return self.image_path(seq, stem).is_file()

    def frame_suffix(self, seq: str) -> str:
        """The frames' file suffix (".png", ".jpg"): whether the DCT-domain reduction applies."""
        return self.image_path(seq, "0").suffix.lower()

    def intrinsics(self, seq: str, stem: str) -> np.ndarray:
        raise NotImplementedError

    def category(self, seq: str) -> str:
        return "default"

    def native_shape(self, seq: str) -> tuple[int, int]:
        """(h, w) of the sequence's stored frames; read from one frame and cached."""
        if seq not in self._native:
            if self._first_stem is None:   # one pass over the items, not one per sequence
                self._first_stem = {}
                for q, st in self.items:
                    self._first_stem.setdefault(q, st)
            self._native[seq] = self.read_frame(seq, self._first_stem[seq]).shape[:2]
        return self._native[seq]

    def output_shape(self, seq: str) -> tuple[int, int] | None:
        """Training shape of a sequence: ``portrait_shape`` for portrait frames when set."""
        if self.portrait_shape is not None:
            h, w = self.native_shape(seq)
            if h > w:
                return self.portrait_shape
        return self.shape

    def decode_reduction(self, seq: str, out_shape: tuple[int, int] | None) -> int:
        """Largest JPEG DCT reduction (1, 2, 4) that still decodes at least the output size.

        ``official``: always 1, a full decode then PIL's bilinear resize, as the official loaders (the
        DCT-domain reduction filters differently: 0.4 grey levels mean at 384x640). The paper's
        full-resolution AR-Aug frames never reduce anyway.
        """
        if self.convention == "official":
            return 1
        if out_shape is None or self.frame_suffix(seq) not in (".jpg", ".jpeg"):
            return 1
        h, w = self.native_shape(seq)
        r = 1
        while r < 4 and h >= 2 * r * out_shape[0] and w >= 2 * r * out_shape[1]:
            r *= 2
        return r

    def group(self, i: int):
        """Items of one group share an output shape and may be batched together."""
        return self.output_shape(self.items[i][0])

    def item_shape(self, i: int) -> tuple[int, int]:
        """(h, w) of item i's loaded frames: what AR-Aug crops from."""
        seq = self.items[i][0]
        return self.output_shape(seq) or self.native_shape(seq)

    def support_stem(self, seq: str, stem: str, offset: int) -> str:
        """The stem ``offset`` frames away; FrameError when that frame does not exist (a gap)."""
        width = len(stem)
        s = f"{int(stem) + offset:0{width}d}"
        if int(stem) + offset < 0 or not self.has_frame(seq, s):
            raise MissingSupport(f"support frame {seq}/{s} (offset {offset:+d}) does not exist")
        return s

    # --- items -------------------------------------------------------------------------------
    def read_split(self, split_file: Path, parse_line, expected: str) -> list[tuple[str, str]]:
        """Items of a split file, checked against the disk once (one listing per folder).

        ``parse_line(parts) -> (seq, stem)`` turns a line's fields into an item; a line it cannot
        parse, a missing folder, missing frames or an empty file each raise an error naming the file.
        """
        items, missing = [], []
        templates: dict[str, tuple[str, str, str] | None] = {}
        listings: dict[str, set[str]] = {}
        for n, line in enumerate(split_file.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                seq, stem = parse_line(line.split())
            except (ValueError, IndexError, KeyError):
                raise ValueError(f"{split_file}:{n}: expected '{expected}', got '{line}'") from None
            if seq not in templates:
                templates[seq] = self._path_template(seq)
            t = templates[seq]
            if t is None:
                folder, name = os.path.split(os.fspath(self.image_path(seq, stem)))
            else:
                folder, name = t[0], t[1] + stem + t[2]
            if folder not in listings:
                if not os.path.isdir(folder):
                    raise FileNotFoundError(f"{split_file}:{n}: folder '{folder}' does not exist")
                listings[folder] = set(os.listdir(folder))
            if name not in listings[folder]:
                missing.append(os.path.join(folder, name))
            items.append((seq, stem))
        if missing:
            raise FileNotFoundError(f"split file '{split_file}' names {len(missing)} frames absent on disk, "
                                    f"e.g. {missing[:3]}")
        if not items:
            raise ValueError(f"split file '{split_file}' is empty: expected lines '{expected}'")
        return items

    def _path_template(self, seq: str) -> tuple[str, str, str] | None:
        """(folder, prefix, suffix) with ``image_path(seq, stem) == folder/prefix+stem+suffix``, or None
        when ``image_path`` does more than format the stem into the file name. Building one Path per
        line made reading a 190k-line split take seconds."""
        mark = "\x00stem\x00"
        try:
            folder, name = os.path.split(os.fspath(self.image_path(seq, mark)))
        except (ValueError, TypeError, KeyError):
            return None
        if mark in folder or name.count(mark) != 1:
            return None
        prefix, suffix = name.split(mark)
        return folder, prefix, suffix

    def __len__(self) -> int:
        return len(self.items)

    def offset_limit(self, seq: str) -> int:
        if isinstance(self.max_offset, int):
            return self.max_offset
        cat = self.category(seq).lower()
        for key, val in dict(self.max_offset).items():
            if cat.startswith(str(key).lower()):
                return int(val)
        return int(dict(self.max_offset).get("default", 1))

    def load(self, i: int, rng: np.random.Generator, ar: ARParams | None = None) -> dict:
        seq, stem = self.items[i]
        k = sample_support_offset(self.offset_limit(seq), self.randomize_supports, rng)
        stems = [stem, self.support_stem(seq, stem, -k), self.support_stem(seq, stem, +k)]
        imgs, K = [], self.intrinsics(seq, stem)
        out_shape = self.output_shape(seq)
        reduce = self.decode_reduction(seq, out_shape)
        nh, nw = self.native_shape(seq) if reduce > 1 else (None, None)
        for s in stems:
            img = self.read_frame(seq, s, reduce)
            # Scale factors from the native frame, whatever size the decoder returned.
            ih, iw = img.shape[:2]
            img, sx, sy = resize_image(img, out_shape)
            if reduce > 1:
                sx, sy = sx * iw / nw, sy * ih / nh
            imgs.append(img)
        if len({im.shape for im in imgs}) != 1:
            raise FrameError(f"frames of {seq} around {stem} differ in size: {[im.shape for im in imgs]}")
        K = scale_intrinsics(torch.from_numpy(K), sx, sy, self.convention).numpy()
        clean, K, jitter_seed = self.augment.flip_and_draw(np.stack(imgs), K.astype(np.float32), rng)
        if ar is not None and self.ar_aug is None:
            raise RuntimeError(f"{self.name}: the sampler sent an AR-Aug draw but no AspectRatioAug is attached")
        late = ar is not None and self.augment.jitter_after_ar_aug
        jittered = None if jitter_seed is None or late else self.augment.jiggle(clean, jitter_seed)
        if ar is not None and jittered is None:
            clean, K = self.ar_aug.apply(clean, K, ar)
        elif ar is not None:
            both, K = self.ar_aug.apply(torch.cat([clean, jittered]), K, ar)
            clean, jittered = both.chunk(2)
        if jitter_seed is not None and late:
            jittered = self.augment.jiggle(clean, jitter_seed)
        jittered = clean if jittered is None else jittered
        return {"imgs": clean, "imgs_aug": jittered, "K": K, "offsets": torch.tensor([-k, k]), "index": i}

    def _redraw(self, i: int, rng: np.random.Generator) -> int:
        """Another index of the same group, so the replacement still fits in the batch."""
        if self._by_group is None:
            self._by_group = {}
            for j in range(len(self)):
                self._by_group.setdefault(self.group(j), []).append(j)
        same = self._by_group[self.group(i)]
        return int(same[rng.integers(len(same))])

    def _warn_damage(self, e: FrameError) -> None:
        """One warning per damaged file or chunk in this worker, naming it."""
        source = e.source or str(e)
        if source in self._warned_sources:
            return
        self._warned_sources.add(source)
        log.warning("%s: %s; redrawing the sample (further faults of '%s' are counted in "
                    "train/redraws_damaged without a warning)", self.name, e, source)

    def __getitem__(self, key) -> dict:
        """``key`` is an index, or ``(index, seed, ar_params)`` from ``GroupedBatchSampler``: the
        item's randomness (supports, flip, jitter, redraws) then comes from its own seed, not from
        the worker, so a resumed run loads exactly the same batches."""
        i, seed, ar = key if isinstance(key, tuple) else (key, None, None)
        if seed is None:   # plain indexing: drawn from torch's RNG, which Lightning seeds per worker
            seed = int(torch.randint(0, 2 ** 31 - 1, (1,)).item())
        rng = np.random.default_rng(seed)
        errors, requested, damaged = [], i, 0
        for attempt in range(self.max_retries + 1):
            try:
                sample = self.load(i, rng, ar)
                # "index" is the item loaded, "requested" the one the sampler drew (they differ after a redraw).
                sample["redraws"], sample["requested"] = attempt, requested
                sample["redraws_damaged"] = damaged
                return sample
            except FrameError as e:
                errors.append(str(e))
                self.n_redraws += 1
                if not isinstance(e, MissingSupport):
                    damaged += 1
                    self.n_damaged += 1
                    self._warn_damage(e)
                i = self._redraw(i, rng)
        raise RuntimeError(f"{self.name}: {self.max_retries + 1} consecutive samples failed to load; "
                           f"last errors: {errors[-3:]}")


class SlowTVDataset(VideoDataset):
    """SlowTV layout: ``<root>/<seq>/<stem>.png``, ``<root>/<seq>/intrinsics.txt``,
    ``<root>/splits/<split>/<mode>_files.txt`` with ``<seq> <stem>`` lines and
    ``<root>/categories.txt`` (one category per sequence, in order). The embedded synthetic dataset
    uses this same class. A sequence built with ``--intrinsics learned`` has an
    ``intrinsics_unknown`` marker instead of ``intrinsics.txt``: its items' K is NaN
    (``kbr.data.intrinsics``) and ``unknown_intrinsics()`` names it."""

    def __init__(self, root: str | Path, split: str = "all", mode: str = "train", ext: str = ".png", **kwargs):
        super().__init__(name=kwargs.pop("name", f"slowtv[{split}/{mode}]"), mode=mode, **kwargs)
        self.root = Path(root)
        self.ext = ext  # ".jpg" for a root converted by kbr-prepare
        if not self.root.is_dir():
            raise FileNotFoundError(
                f"dataset root '{self.root}' does not exist. Expected the SlowTV layout: "
                "<root>/<seq>/<frame:010d>.png, <root>/<seq>/intrinsics.txt, "
                "<root>/splits/<split>/{train,val}_files.txt")
        split_file = self.root / "splits" / split / f"{mode}_files.txt"
        if not split_file.is_file():
            avail = sorted(p.name for p in (self.root / "splits").glob("*")) if (self.root / "splits").is_dir() else []
            raise FileNotFoundError(f"missing split file '{split_file}' (available splits: {avail or 'none'})")
        self.split_file = split_file
        self.items = self.read_split(split_file, lambda parts: (parts[0], parts[1]), "<seq> <stem>")
        self._K = {seq: sequence_intrinsics(self.root / seq) for seq in {s for s, _ in self.items}}
        cat_file = self.root / "categories.txt"
        self._cats = cat_file.read_text().split("\n") if cat_file.is_file() else []

    def image_path(self, seq: str, stem: str) -> Path:
        return self.root / seq / f"{stem}{self.ext}"

    def intrinsics(self, seq: str, stem: str) -> np.ndarray:
        return self._K[seq]

    def unknown_intrinsics(self) -> list[str]:
        """Sequences whose K is unknown (NaN): only a run that learns K can train on them."""
        return sorted(seq for seq, K in self._K.items() if is_unknown_K(K))

    def category(self, seq: str) -> str:
        i = int(seq) if seq.isdigit() else -1
        return self._cats[i].strip() if 0 <= i < len(self._cats) and self._cats[i].strip() else "default"

    # --- ground truth (synthetic data only has it) --------------------------------------------
    def depth_path(self, seq: str, stem: str) -> Path:
        return self.root / seq / "depth" / f"{stem}.npy"

    def load_eval(self, i: int) -> dict:
        """Native-resolution image, ground-truth depth and K for evaluation."""
        seq, stem = self.items[i]
        p = self.depth_path(seq, stem)
        if not p.is_file():
            raise FileNotFoundError(f"no ground-truth depth '{p}' for test frame {seq}/{stem}")
        return {"image": read_image(self.image_path(seq, stem)), "depth": np.load(p),
                "K": self.intrinsics(seq, stem).astype(np.float32), "seq": seq, "stem": stem}
