"""The protocol switch, the shared caches (locks, read-only data, streaming export), CPU counting,
the MDEC submission format and kbr-eval's help."""
import multiprocessing as mp
import os
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from kbr.config import CONFIG_DIR
from kbr.eval.datasets.base import EvalDataset, export_targets
from kbr.eval.protocol import PROTOCOLS, check_protocol, protocol_path

# The official BenchmarkPredictor's network input per dataset (h, w).
OFFICIAL_INPUT_SHAPES = {"ddad": (416, 640), "diode_indoors": (480, 640), "diode_outdoor": (480, 640),
                         "nyud": (480, 640), "tum": (480, 640), "sintel": (288, 640), "kitti_eigen_zhou": (192, 640),
                         "kitti_eigen_benchmark": (192, 640), "syns_val": (192, 640), "syns_test": (192, 640),
                         "mc": (384, 640)}


def test_every_eval_config_states_the_official_input_size():
    for name, shape in OFFICIAL_INPUT_SHAPES.items():
        cfg = yaml.safe_load((CONFIG_DIR / "eval" / f"{name}.yaml").read_text())
        assert tuple(cfg["shape"]) == shape, name
    assert yaml.safe_load((CONFIG_DIR / "evaluate.yaml").read_text())["protocol"] == "official"
    # Only NYUD uses a crop in the official eval configs.
    crops = {n: yaml.safe_load((CONFIG_DIR / "eval" / f"{n}.yaml").read_text())["crop"] for n in OFFICIAL_INPUT_SHAPES}
    assert {n for n, c in crops.items() if c} == {"nyud"}


def test_protocol_names_and_paths():
    assert PROTOCOLS == ("official", "corrected")
    with pytest.raises(ValueError, match="unknown evaluation protocol 'fixed'.*official"):
        check_protocol("fixed")
    p = Path("/runs/base/042/results/syns_val_last_lsqr.yaml")
    assert protocol_path(p, "official") == p
    assert protocol_path(p, "corrected") == Path("/runs/base/042/results_corrected/syns_val_last_lsqr.yaml")


def test_syns_non_finite_depth_kept_when_official(tmp_path):
    from eval_fixtures import make_syns
    from kbr.eval.datasets import create_eval_dataset

    make_syns(tmp_path)
    depth_file = tmp_path / "01" / "depths" / "00.npy"
    d = np.load(depth_file)
    d[100, :5] = np.nan
    np.save(depth_file, d)
    off = create_eval_dataset("syns_val", tmp_path, protocol="official").load(0)["depth"]
    cor = create_eval_dataset("syns_val", tmp_path, protocol="corrected").load(0)["depth"]
    assert np.isnan(off[100, :5]).all() and (cor[100, :5] == 0).all()


class SlowDataset(EvalDataset):
    """Items that take a while to load; every load is logged to a file (counts exports)."""

    name = "slow"

    def __init__(self, log: Path, n: int = 4, delay: float = 0.15, shapes=((6, 8),), protocol="official"):
        super().__init__()
        self.items, self.log, self.delay, self.shapes = list(range(n)), log, delay, shapes
        self.protocol, self.source = protocol, "/data/slow"

    def load(self, i):
        with open(self.log, "a") as f:
            f.write(f"{os.getpid()} {i}\n")
        time.sleep(self.delay)
        h, w = self.shapes[i % len(self.shapes)]
        depth = np.full((h, w), 1.0 + i, np.float32)
        return {"image": None, "depth": depth, "K": np.eye(4, dtype=np.float32), "name": f"item{i}",
                "edge": depth > 1.5}


def _export_job(args):
    from kbr.eval.cache import ensure_targets

    log, path = args
    return str(ensure_targets(SlowDataset(Path(log)), Path(path), progress=False))


def test_two_processes_exporting_the_same_targets_produce_one_valid_file(tmp_path):
    path, log = tmp_path / "targets" / "slow.npz", tmp_path / "loads.txt"
    with mp.get_context("fork").Pool(2) as pool:
        outs = pool.map(_export_job, [(log, path), (log, path)])
    assert outs == [str(path)] * 2
    loads = log.read_text().split("\n")[:-1]
    assert len(loads) == 4 and len({line.split()[0] for line in loads}) == 1     # exported once, by one job
    with np.load(path) as f:
        assert np.array_equal(f["depth"][:, 0, 0], [1, 2, 3, 4]) and str(f["protocol"]) == "official"
    assert sorted(p.name for p in path.parent.iterdir()) == ["slow.npz", "slow.npz.lock"]   # no temporaries


def test_targets_reexported_when_protocol_or_format_differ(tmp_path):
    from kbr.eval.cache import ensure_targets, targets_problem

    log, path = tmp_path / "loads.txt", tmp_path / "slow.npz"
    ensure_targets(SlowDataset(log, delay=0), path, progress=False)
    stamp = path.stat().st_mtime_ns
    ensure_targets(SlowDataset(log, delay=0), path, progress=False)
    assert path.stat().st_mtime_ns == stamp                         # valid: reused
    assert "protocol=official, not corrected" in targets_problem(path, SlowDataset(log, protocol="corrected"))
    np.savez(path, depth=np.zeros((4, 6, 8)), K=np.zeros((4, 4, 4)))     # an export of an older kbr
    assert "format version none" in targets_problem(path, SlowDataset(log))
    ensure_targets(SlowDataset(log, delay=0), path, progress=False)
    assert targets_problem(path, SlowDataset(log)) is None


def test_read_only_targets_folder_falls_back_to_the_cache_dir(tmp_path, monkeypatch, caplog):
    import kbr.eval.cache as cache

    ro = tmp_path / "shared_data" / "targets"
    ro.mkdir(parents=True)
    monkeypatch.setattr(cache, "is_writable_dir", lambda p: Path(p) != ro)   # we run as root: chmod would not stop us
    monkeypatch.setenv("KBR_CACHE_DIR", str(tmp_path / "cache"))
    with caplog.at_level("WARNING", logger="kbr.eval"):
        out = cache.ensure_targets(SlowDataset(tmp_path / "l.txt", delay=0), ro / "slow.npz", progress=False)
    assert out == tmp_path / "cache" / "targets" / "slow.npz" and out.is_file() and not any(ro.iterdir())
    assert "not writable" in caplog.text and str(out) in caplog.text
    monkeypatch.delenv("KBR_CACHE_DIR")
    out = cache.ensure_targets(SlowDataset(tmp_path / "l.txt", delay=0), ro / "slow.npz", run_dir=tmp_path / "run",
                               progress=False)
    assert out == tmp_path / "run" / "targets" / "slow.npz" and out.is_file()
    # A valid file in the read-only folder is simply read.
    export_targets(SlowDataset(tmp_path / "l.txt", delay=0), ro / "slow.npz", progress=False)
    assert cache.ensure_targets(SlowDataset(tmp_path / "l.txt", delay=0), ro / "slow.npz", progress=False) == ro / "slow.npz"


def test_streamed_export_pads_each_map_and_stays_memory_mappable(tmp_path):
    from kbr.eval.pipeline import load_npz

    ds = SlowDataset(tmp_path / "l.txt", n=3, delay=0, shapes=((6, 8), (4, 5), (6, 7)))
    out = export_targets(ds, tmp_path / "t.npz", progress=False)
    t = load_npz(str(out), ["depth", "K"], optional=("edge", "shape", "names"))
    assert isinstance(t["depth"], np.memmap) and isinstance(t["edge"], np.memmap)
    assert t["depth"].shape == (3, 6, 8) and t["shape"].tolist() == [[6, 8], [4, 5], [6, 7]]
    assert (t["depth"][1, :4, :5] == 2).all() and (t["depth"][1, 4:] == 0).all() and (t["depth"][1, :, 5:] == 0).all()
    assert (t["depth"][2, :, :7] == 3).all() and (t["depth"][2, :, 7] == 0).all()
    assert t["edge"][0].sum() == 0 and t["edge"][1, :4, :5].all() and not t["edge"][1, 4:].any()
    assert list(t["names"]) == ["item0", "item1", "item2"]
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_atomic_writes_use_unique_temporary_names(tmp_path, monkeypatch):
    from kbr.io import atomic_write_text, temporary_path

    a, b = temporary_path(tmp_path / "r.yaml"), temporary_path(tmp_path / "r.yaml")
    assert a != b and str(os.getpid()) in a.name and a.parent == tmp_path
    atomic_write_text(tmp_path / "r.yaml", "x: 1\n")
    assert (tmp_path / "r.yaml").read_text() == "x: 1\n" and len(list(tmp_path.iterdir())) == 1


def test_available_cpus_follows_the_job_allocation(monkeypatch):
    from kbr.io import available_cpus

    monkeypatch.delenv("SLURM_CPUS_PER_TASK", raising=False)
    assert available_cpus() == len(os.sched_getaffinity(0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5})
    assert available_cpus() == 6
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "3")
    assert available_cpus() == 3


def test_challenge_submission_format_and_errors(tmp_path):
    from kbr.cli.evaluate_arrays import main as eval_main
    from kbr.eval.challenge import write_challenge_submission

    pred = np.random.default_rng(0).uniform(0.01, 10, (775, 6, 20)).astype(np.float32)
    out = write_challenge_submission(pred, tmp_path / "sub.zip")
    with zipfile.ZipFile(out) as zf, zf.open("pred.npz") as f, np.load(f) as npz:
        assert zf.namelist() == ["pred.npz"] and np.array_equal(npz["pred"], pred)
    with pytest.raises(ValueError, match="775 images in its split, the predictions 774"):
        write_challenge_submission(pred[:-1], tmp_path / "s.zip")
    with pytest.raises(ValueError, match="SYNS-Patches.*not 'kitti_eigen_zhou'"):
        write_challenge_submission(pred, tmp_path / "s.zip", "kitti_eigen_zhou")
    bad = pred.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN/inf in 1 images, e.g. index \\[3\\]"):
        write_challenge_submission(bad, tmp_path / "s.zip")
    with pytest.raises(ValueError, match="must be a .zip"):
        write_challenge_submission(pred, tmp_path / "s.npz")
    assert not (tmp_path / "s.zip").exists()
    # From the command line, converting an existing predictions file.
    np.savez(tmp_path / "p.npz", pred=pred[:400], disparity=np.array("scaled"))
    assert eval_main(["--preds", str(tmp_path / "p.npz"), "--export-challenge", str(tmp_path / "v.zip"),
                      "--dataset", "syns_val"]) == 0
    assert zipfile.ZipFile(tmp_path / "v.zip").namelist() == ["pred.npz"]


def test_help_explains_every_key_and_shows_the_defaults(capsys):
    """kbr-eval --help is Hydra's, with kbr's template: every key of conf/evaluate.yaml is explained
    and the composed defaults follow; kbr-eval-arrays documents every option's default."""
    import yaml

    from kbr.cli.evaluate import main as eval_main
    from kbr.cli.evaluate_arrays import build_parser
    from kbr.config import CONFIG_DIR

    assert eval_main(["--help"]) == 0
    text = capsys.readouterr().out
    keys_part, defaults_part = text.split("== Keys (key=value) ==")[1].split("== Defaults (the composed config) ==")
    keys = [k for k in yaml.safe_load((CONFIG_DIR / "evaluate.yaml").read_text()) if k not in ("defaults", "hydra")]
    assert len(keys) >= 13
    for key in keys + ["eval"]:
        line = next((ln for ln in keys_part.splitlines() if ln.strip().startswith(f"{key}=")), None)
        assert line is not None and len(line.split(None, 1)[1]) > 10, (key, line)
    defaults = yaml.safe_load(defaults_part.split("Examples:")[0])
    assert defaults["align"] == "lsqr" and defaults["ckpt"] == "???" and defaults["batch_size"] == 8
    assert defaults["eval"]["name"] == "syns_val" and defaults["workers"] is None
    for action in build_parser()._actions:
        if action.dest != "help":
            assert action.help and "%(default)" not in action.help, action.dest
