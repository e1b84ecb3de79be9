"""The learned camera intrinsics of a run, per training sequence, beside its checkpoints.

With ``method.learn_K=true`` the pose network predicts K for every frame pair. The training logs
show it per batch (``K/fx`` ...), on augmented frames (AR-Aug crops change the normalised focal
length). What a user of their own video wants is the camera of each video: :class:`LearnedIntrinsics`
predicts it on fixed, unaugmented frame pairs of every sequence whenever a checkpoint is saved and
at the end of training, and writes ``<dirpath>/intrinsics_learned.txt`` (normalised and in pixels, at
the network input and at the frames' native size) and logs ``K_learned/{fx,fy,cx,cy}`` (normalised,
median over the sequences). Training is untouched: the pose network runs in eval mode without
gradients, the frames are read with their own seeds and every RNG stream is restored.
"""
from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import numpy as np
import torch

from kbr.data.intrinsics import is_unknown_K
from kbr.geometry import intrinsics_from_normalised
from kbr.io import atomic_write_text
from kbr.periodic_eval import rng_untouched

log = logging.getLogger(__name__)

FILENAME = "intrinsics_learned.txt"
COLUMNS = ("seq", "pairs", "fx/W", "fy/H", "cx/W", "cy/H", "h", "w", "fx", "fy", "cx", "cy",
           "H", "W", "fx_native", "fy_native", "cx_native", "cy_native", "data_fx/W")


def sequence_items(items: list[tuple[str, str]], per_sequence: int, max_sequences: int) -> dict[str, list[int]]:
    """Up to ``per_sequence`` item indices spread evenly over each of the first ``max_sequences``
    sequences (in order of appearance): the same pairs at every checkpoint."""
    by_seq: dict[str, list[int]] = {}
    for i, (seq, _) in enumerate(items):
        if seq in by_seq or len(by_seq) < max_sequences:
            by_seq.setdefault(seq, []).append(i)
    return {seq: [idx[j] for j in np.linspace(0, len(idx) - 1, min(per_sequence, len(idx))).round().astype(int)]
            for seq, idx in by_seq.items()}


def normalised_K(K: np.ndarray, h: int, w: int, convention: str) -> np.ndarray:
    """(fx/W, fy/H, cx/W, cy/H) of a pixel K, the inverse of ``intrinsics_from_normalised``."""
    off = 0.5 if convention == "corrected" else 0.0
    return np.array([K[0, 0] / w, K[1, 1] / h, (K[0, 2] + off) / w, (K[1, 2] + off) / h])


class LearnedIntrinsics(L.Callback):
    """``<dirpath>/intrinsics_learned.txt`` and ``K_learned/*`` logs at each checkpoint and at the end
    (global rank 0; nothing when the pose network has no intrinsics heads).

    Each row is one sequence of each training dataset (``max_sequences`` per dataset): the median
    over ``pairs_per_sequence`` (target, previous frame) pairs of its validation frames (training frames
    when there is no validation split), unaugmented, of the predicted normalised K, and that
    K in pixels at the network input (h, w) and at the frames' native size (H, W), with the dataset's
    own fx/W beside it (nan where the dataset has no K, ``--intrinsics learned``).
    """

    def __init__(self, dirpath: str | Path, pairs_per_sequence: int = 8, max_sequences: int = 8):
        if pairs_per_sequence < 1 or max_sequences < 1:
            raise ValueError(f"pairs_per_sequence={pairs_per_sequence} and max_sequences={max_sequences}: both >= 1")
        self.dirpath, self.pairs, self.max_sequences = Path(dirpath), int(pairs_per_sequence), int(max_sequences)
        self._last_step = -1
        self._datasets: dict[str, list] = {}

    @property
    def path(self) -> Path:
        return self.dirpath / FILENAME

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        self.update(trainer, pl_module)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.update(trainer, pl_module)

    def update(self, trainer: L.Trainer, pl_module: L.LightningModule) -> list[dict] | None:
        """Predict, write and log now (once per global step); returns the rows, None when skipped."""
        pose = getattr(pl_module, "pose_net", None)
        if (pose is None or not getattr(pose, "learn_K", False) or not trainer.is_global_zero
                or trainer.sanity_checking or trainer.global_step == self._last_step):
            return None
        self._last_step = trainer.global_step
        if getattr(trainer, "datamodule", None) is None:   # fit() with bare loaders: no sequences to read
            return None
        try:
            rows = self.predict(trainer.datamodule, pose, pl_module.device)
        except Exception as e:  # noqa: BLE001 - a report must never kill the training it reports on
            log.error("learned intrinsics at step %d not written: %s", trainer.global_step, e)
            return None
        if not rows:
            log.warning("learned intrinsics at step %d: no sequence gave a frame pair", trainer.global_step)
            return None
        atomic_write_text(self.path, format_table(rows, trainer.global_step, getattr(pose, "convention", "official")))
        med = {k: float(np.median([r[k] for r in rows])) for k in ("fx/W", "fy/H", "cx/W", "cy/H")}
        for logger in trainer.loggers:
            logger.log_metrics({f"K_learned/{k[:2]}": v for k, v in med.items()}, step=trainer.global_step)
        log.info("learned K at step %d (median of %d sequence(s)): fx/W %.4f fy/H %.4f cx/W %.4f cy/H %.4f -> %s",
                 trainer.global_step, len(rows), *med.values(), self.path)
        return rows

    def _sources(self, dm, mode: str) -> list:
        """The datasets of ``mode`` without flips, jitter or AR-Aug and with the nearest supports (k = 1:
        only a sequence's last frame lacks one), built once."""
        if mode not in self._datasets:
            ds = dm.dataset_fn(mode=mode, randomize_supports=False, augment=None)
            self._datasets[mode] = list(getattr(ds, "datasets", [ds]))
        return self._datasets[mode]

    @torch.no_grad()
    def predict(self, dm, pose: torch.nn.Module, device: torch.device) -> list[dict]:
        """Rows from the validation frames, else (no validation split, or no pair in it) the training frames."""
        convention = getattr(pose, "convention", "official")
        rows, was_training = [], pose.training
        with rng_untouched(device):
            try:
                pose.eval()
                for mode in dict.fromkeys(m for m in (getattr(dm, "val_mode", None), "train") if m):
                    try:
                        datasets = self._sources(dm, mode)
                    except (FileNotFoundError, ValueError) as e:   # e.g. no such split
                        log.debug("learned intrinsics: no %s frames: %s", mode, e)
                        continue
                    for ds in datasets:
                        for seq, idx in sequence_items(ds.items, self.pairs, self.max_sequences).items():
                            row = self._sequence_row(ds, seq, idx, pose, device, convention)
                            if row is not None:
                                rows.append(row)
                    if rows:
                        break
            finally:
                pose.train(was_training)
        return rows

    def _sequence_row(self, ds, seq: str, idx: list[int], pose, device, convention: str) -> dict | None:
        targets, supports, data_fx = [], [], []
        for i in idx:
            try:   # each item's own seed: the same supports every time, no global RNG drawn
                s = ds.load(i, np.random.default_rng(i), None)
            except Exception as e:  # noqa: BLE001 - FrameError (a gap, a missing support) and the like
                log.debug("learned intrinsics: %s item %d skipped: %s", seq, i, e)
                continue
            targets.append(s["imgs"][0])
            supports.append(s["imgs"][1])
            K = s["K"].numpy() if torch.is_tensor(s["K"]) else np.asarray(s["K"])
            data_fx.append(np.nan if is_unknown_K(K) else K[0, 0] / s["imgs"].shape[-1])
        if not targets:
            return None
        t, sup = torch.stack(targets).to(device), torch.stack(supports).to(device)
        out = pose.forward_normalised(t, sup)
        fs, cs = out["fs"].float().median(0).values, out["cs"].float().median(0).values
        h, w = t.shape[-2:]
        H, W = ds.native_shape(seq)
        K_net = intrinsics_from_normalised(fs[None], cs[None], h, w, convention)[0].cpu().numpy()
        K_nat = intrinsics_from_normalised(fs[None], cs[None], H, W, convention)[0].cpu().numpy()
        fs, cs = fs.cpu().numpy(), cs.cpu().numpy()
        return {"seq": seq, "pairs": len(targets), "fx/W": float(fs[0]), "fy/H": float(fs[1]), "cx/W": float(cs[0]),
                "cy/H": float(cs[1]), "h": int(h), "w": int(w), "fx": K_net[0, 0], "fy": K_net[1, 1],
                "cx": K_net[0, 2], "cy": K_net[1, 2], "H": int(H), "W": int(W), "fx_native": K_nat[0, 0],
                "fy_native": K_nat[1, 1], "cx_native": K_nat[0, 2], "cy_native": K_nat[1, 2],
                "data_fx/W": float(np.median(data_fx))}


def format_table(rows: list[dict], step: int, convention: str) -> str:
    lines = [f"# kbr learned intrinsics at step {step}: the pose network's K per sequence, median over frame pairs",
             "# fx/W fy/H cx/W cy/H: normalised (fractions of the width and height); fx fy cx cy: pixels at the "
             "network input h x w; *_native: pixels at the frames' native H x W",
             f"# pixel convention '{convention}' (docs/fidelity.md); data_fx/W: the dataset's own K, nan when unknown",
             "# " + " ".join(COLUMNS)]
    for r in rows:
        lines.append(" ".join(str(r[c]) if isinstance(r[c], (int, str)) else f"{r[c]:.6g}" for c in COLUMNS))
    return "\n".join(lines) + "\n"


def read_table(path: str | Path) -> list[dict]:
    """The rows of an ``intrinsics_learned.txt`` (column name -> value; seq stays a string)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        vals = line.split()
        if len(vals) != len(COLUMNS):
            raise ValueError(f"'{path}': expected {len(COLUMNS)} columns ({' '.join(COLUMNS)}), got '{line}'")
        rows.append({c: (v if c == "seq" else float(v)) for c, v in zip(COLUMNS, vals)})
    return rows
