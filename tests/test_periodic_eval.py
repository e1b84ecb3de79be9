"""Learning curves with ground truth (kbr.periodic_eval.PeriodicEval): tiny in-process runs with the
periodic evaluation off, on the data's test split, and on zero-shot datasets (one of them not on
disk). The weights must be bit-identical, the logged values those of the evaluators used after
training, and a missing dataset must cost one logged error, not the run."""
from __future__ import annotations

import csv
import itertools
import logging
import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_overrides
from hydra.utils import instantiate

from kbr.config import compose_config
from kbr.train import run

KEY = "zero_shot/synthetic/lsqr/AbsRel"
N_IMAGES = 4              # of the tiny test split's 6: the subset must be a prefix, not the whole split
# 2 epochs of 2 steps: evaluations at step 0 (the curve's start) and at the end of each epoch.
BASE = ["+trainer.limit_train_batches=2", "trainer.max_epochs=2", "evaluate=false", f"data.eval.every_n_images={N_IMAGES}"]
STEPS = [0, 2, 4]


def _train(data: Path, run_dir: Path, *extra: str):
    cfg = compose_config([*tiny_overrides(data, run_dir), *BASE, *extra], run_dir)
    run(cfg)
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    return cfg, ckpt


def _rows(run_dir: Path) -> list[dict]:
    with (run_dir / "csv" / "version_0" / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def _curve(rows: list[dict], key: str) -> dict[int, dict]:
    """step -> the row that logged ``key`` there (one row per evaluation)."""
    out = {}
    for r in rows:
        if r.get(key):
            assert int(r["step"]) not in out, f"two rows of {key} at step {r['step']}"
            out[int(r["step"])] = r
    return out


@pytest.fixture(scope="module")
def runs(tiny_synthetic, tmp_path_factory):
    """Three runs of the same seed: periodic evaluation off, on the test split, on zero-shot datasets."""
    root = tmp_path_factory.mktemp("periodic")
    data_dir = root / "data"
    data_dir.mkdir()
    (data_dir / "synthetic_v7").symlink_to(tiny_synthetic)       # where conf/eval/synthetic.yaml looks
    out = {"data_dir": data_dir}
    out["off"] = (root / "off", *_train(tiny_synthetic, root / "off", "data.eval.every_n_epochs=null"))
    out["test"] = (root / "test", *_train(tiny_synthetic, root / "test", "data.eval.every_n_epochs=1"))
    # No test split: the zero-shot path (its own DataLoader, which draws from torch's RNG); nyud is not on disk.
    handler = _Records()
    logging.getLogger("kbr.periodic_eval").addHandler(handler)
    try:
        out["zs"] = (root / "zs", *_train(tiny_synthetic, root / "zs", "data.eval.every_n_epochs=1", "+data.test_mode=null",
                                          "+data.eval.datasets=[synthetic,nyud]", f"paths.data_dir={data_dir}"))
    finally:
        logging.getLogger("kbr.periodic_eval").removeHandler(handler)
    out["zs_errors"] = [r for r in handler.records if r.levelno >= logging.ERROR]
    return out


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


def test_weights_bit_identical_and_curve_logged(runs):
    _, _, off = runs["off"]
    for name in ("test", "zs"):
        run_dir, _, on = runs[name]
        assert on["global_step"] == off["global_step"] == 4
        assert on["state_dict"].keys() == off["state_dict"].keys()
        different = [k for k, v in off["state_dict"].items() if not torch.equal(v, on["state_dict"][k])]
        assert not different, f"{name}: periodic evaluation changed {len(different)} tensors, e.g. {different[:3]}"
        curve = _curve(_rows(run_dir), KEY)
        assert sorted(curve) == STEPS, name
        assert all(math.isfinite(float(r[KEY])) and float(r[KEY]) > 0 for r in curve.values())
        assert _curve(_rows(run_dir), "zero_shot/synthetic/median/RMSE").keys() == curve.keys()
    assert not any(k.startswith("zero_shot/") for r in _rows(runs["off"][0]) for k, v in r.items() if v)


def test_test_split_value_is_evaluate_network_on_the_first_images(runs):
    """The last row (end of the last epoch) against the final weights evaluated as kbr.train does."""
    from kbr.eval.evaluate import evaluate_network
    from kbr.eval.predict import load_depth_net

    run_dir, cfg, _ = runs["test"]
    # In the layout training gives it (model.channels_last): contiguous convolutions differ in the
    # last bits, which the lsqr fit of a barely trained network amplifies to ~3e-4.
    assert cfg.model.channels_last
    net = load_depth_net(run_dir / "checkpoints" / "last.ckpt").to(memory_format=torch.channels_last)
    dm = instantiate(cfg.data, _partial_=True)(ar_aug=None)
    ev = cfg.data.eval
    ref = evaluate_network(net, itertools.islice(dm.test_items(), N_IMAGES), n_pixels=int(ev.n_pixels),
                           aligns=tuple(ev.aligns), min_depth=ev.min_depth, max_depth=ev.max_depth, progress=False)
    whole = evaluate_network(net, dm.test_items(), n_pixels=int(ev.n_pixels), aligns=("lsqr",), progress=False)
    assert whole["lsqr"]["AbsRel"] != pytest.approx(ref["lsqr"]["AbsRel"], rel=1e-6)   # 4 of 6 images: a real subset
    row = _curve(_rows(run_dir), KEY)[STEPS[-1]]
    for align, metrics in ref.items():
        for k, v in metrics.items():
            assert float(row[f"zero_shot/synthetic/{align}/{k}"]) == pytest.approx(v, rel=1e-9, abs=1e-12), (align, k)


def test_zero_shot_value_is_kbr_eval_on_the_first_images_and_missing_dataset_skipped(runs, tmp_path, monkeypatch):
    import kbr.eval.predict
    from kbr.eval.pipeline import dataset_eval_config, evaluate_checkpoint

    load = kbr.eval.predict.load_depth_net_and_config      # kbr-eval's network, in training's layout (above)
    monkeypatch.setattr(kbr.eval.predict, "load_depth_net_and_config",
                        lambda *a, **k: (lambda net, c: (net.to(memory_format=torch.channels_last), c))(*load(*a, **k)))

    run_dir, _, ckpt = runs["zs"]
    assert ckpt["epoch"] == 1                     # the run completed although nyud is not on disk
    rows = _rows(run_dir)
    assert not any(k.startswith("zero_shot/nyud") for r in rows for k, v in r.items() if v)
    errors = runs["zs_errors"]
    assert len(errors) == 1 and "nyud" in errors[0].getMessage(), [e.getMessage() for e in errors]
    cfg = dataset_eval_config("synthetic", {"data_dir": str(runs["data_dir"])}, ckpt=str(run_dir / "checkpoints" / "last.ckpt"),
                              align=["lsqr", "median"], limit=N_IMAGES, workers=1, progress=False,
                              results_dir=str(tmp_path), eval_targets_dir=str(tmp_path / "targets"))
    ref = evaluate_checkpoint(cfg)
    row = _curve(rows, KEY)[STEPS[-1]]
    for align in ("lsqr", "median"):
        logged = {k[len(f"zero_shot/synthetic/{align}/"):]: float(v) for k, v in row.items()
                  if k.startswith(f"zero_shot/synthetic/{align}/") and v}
        assert "AbsRel" in logged and set(logged) < set(ref[align])   # kbr-eval adds the point-cloud metrics
        for k, v in logged.items():
            assert v == pytest.approx(ref[align][k], rel=1e-9, abs=1e-12), (align, k)


def test_rng_untouched_restores_every_stream():
    from kbr.periodic_eval import rng_untouched

    before = torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()
    with rng_untouched(torch.device("cpu")):
        torch.rand(3), np.random.rand(3), random.random()
        list(torch.utils.data.DataLoader(range(4), shuffle=True))   # a loader draws its seed from the global RNG
    assert torch.equal(torch.get_rng_state(), before[0])
    assert np.array_equal(np.random.get_state()[1], before[1]) and random.getstate() == before[2]


def test_defaults_on_for_the_demo_off_at_paper_scale(monkeypatch):
    demo = compose_config([], "/tmp/kbr-test-out")
    assert (demo.data.eval.every_n_epochs, demo.data.eval.every_n_images) == (1, 100)
    cb = demo.callbacks.periodic_eval
    assert cb._target_ == "kbr.periodic_eval.PeriodicEval" and (cb.every_n_epochs, cb.n_images) == (1, 100)
    assert compose_config(["preset=paper"], "/tmp/kbr-test-out").callbacks.periodic_eval.every_n_epochs is None
    assert compose_config(["data=kbr_mix"], "/tmp/kbr-test-out").callbacks.periodic_eval.every_n_epochs is None
    monkeypatch.setenv("KBR_SMOKE", "1")
    assert compose_config([], "/tmp/kbr-test-out").callbacks.periodic_eval.n_images == 4
