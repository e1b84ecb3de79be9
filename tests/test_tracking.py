"""W&B: modes, one run per job across restarts, sweep grouping; the W&B sweep of the leave-one-out grid."""
import logging
import math
import socket
from pathlib import Path

import pytest
import yaml

from kbr.tracking import (finish_run, has_wandb_credentials, make_tags, make_wandb_logger, resolve_mode,
                          stored_run_id)

ROOT = Path(__file__).resolve().parents[1]
FAKE_KEY = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    for k in ("WANDB_MODE", "WANDB_API_KEY", "WANDB_IDENTITY_TOKEN_FILE", "WANDB_BASE_URL", "WANDB_DISABLED",
              "WANDB_RUN_ID", "WANDB_SWEEP_ID"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "netrc"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb_config"))
    return monkeypatch


def test_modes_and_credentials(clean_env, tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    assert resolve_mode() == "offline" and "No W&B credentials" in caplog.text   # no key, no mode
    clean_env.setenv("WANDB_API_KEY", FAKE_KEY)
    assert resolve_mode() == "online"
    clean_env.setenv("WANDB_MODE", "offline")
    assert resolve_mode() == "offline"                   # offline although a key exists
    clean_env.setenv("WANDB_MODE", "disabled")
    assert resolve_mode() == "disabled"
    clean_env.delenv("WANDB_MODE")
    clean_env.delenv("WANDB_API_KEY")
    # A self-hosted server: the netrc entry of WANDB_BASE_URL's host counts, api.wandb.ai's does not.
    (tmp_path / "netrc").write_text(f"machine wandb.mylab.org\n  login user\n  password {FAKE_KEY}\n")
    assert not has_wandb_credentials()
    clean_env.setenv("WANDB_BASE_URL", "https://wandb.mylab.org")
    assert has_wandb_credentials() and resolve_mode() == "online"
    clean_env.delenv("WANDB_BASE_URL")
    (tmp_path / "wandb_config").mkdir()
    (tmp_path / "wandb_config" / "settings").write_text("[default]\nbase_url = https://wandb.mylab.org\n")
    assert has_wandb_credentials()                       # `wandb login --host` wrote the host there


def test_tags_and_run_id_file(tmp_path):
    tags = make_tags(["paper"], {"variant": "no_ar_aug", "seed": 42, "preset": None, "model": "kbr",
                                 "method": {"fwd_pose": False, "ar_aug": False, "learn_K": True}})
    assert tags == ["paper", "variant:no_ar_aug", "seed:42", "model:kbr", "fwd_pose:off", "ar_aug:off", "learn_K:on"]
    a = stored_run_id(tmp_path)
    assert stored_run_id(tmp_path) == a and len(a) == 8 and (tmp_path / "wandb_run_id").read_text().strip() == a
    assert stored_run_id(tmp_path, run_id="agent123") == "agent123" == stored_run_id(tmp_path)
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))


def test_finish_run_is_safe_without_a_run():
    from lightning.pytorch.loggers import CSVLogger

    finish_run(None)
    finish_run(False)
    finish_run(CSVLogger("/tmp/kbr-unused-csv"))


def test_offline_run_is_resumed_by_the_next_attempt(clean_env, tmp_path):
    """WANDB_MODE=offline with an API key set: a real offline run, no network (the host does not
    resolve and Python-side non-local connections are refused); the restarted job resumes its id."""
    clean_env.setenv("WANDB_MODE", "offline")
    clean_env.setenv("WANDB_API_KEY", FAKE_KEY)
    clean_env.setenv("WANDB_BASE_URL", "https://wandb.invalid")
    real_connect = socket.socket.connect

    def local_only(self, address):
        if self.family in (socket.AF_INET, socket.AF_INET6) and address[0] not in ("127.0.0.1", "::1", "localhost"):
            raise AssertionError(f"network access to {address}")
        return real_connect(self, address)

    clean_env.setattr(socket.socket, "connect", local_only)
    sweep = tmp_path / "2026-12-12_10-00-00"
    job = sweep / "no_ar_aug" / "042"
    kw = dict(save_dir=str(job), project="kbr", group="ablate_araug", job_type="no_ar_aug", name="no_ar_aug-042",
              sweep_dir=str(sweep), config_for_tags={"variant": "no_ar_aug", "seed": 42, "group": "ablate_araug",
                                                     "method": {"ar_aug": False}}, log_model=False)
    ids = []
    for attempt in range(2):
        logger = make_wandb_logger(**kw)
        run = logger.experiment
        try:
            assert run.offline and run.id == (job / "wandb_run_id").read_text().strip()
            assert run.group == "2026-12-12_10-00-00"       # the sweep folder's name
            assert run.job_type == "no_ar_aug" and {"variant:no_ar_aug", "seed:42", "ar_aug:off"} <= set(run.tags)
            run.log({"train/loss": 1.0 / (attempt + 1)})
            ids.append(run.id)
        finally:
            finish_run(logger)
    assert ids[0] == ids[1]
    offline = sorted(p.name for p in (job / "wandb").glob("offline-run-*"))
    assert len(offline) == 2 and all(ids[0] in name for name in offline)   # `wandb sync` joins them
    # A single run (folder outside the sweep) keeps the experiment's group.
    single = make_wandb_logger(**dict(kw, save_dir=str(tmp_path / "runs" / "x")))
    assert single._wandb_init["group"] == "ablate_araug"
    assert single._wandb_init["id"] != ids[0]


def test_rank_delta_summary_run_offline(clean_env, tmp_path):
    """The sweep's summary run: logged once per distinct table, to the same run id."""
    from kbr.sweep import write_sweep_table
    from kbr.tracking import SUMMARY_RUN_ID_FILE

    clean_env.setenv("WANDB_MODE", "offline")
    root = tmp_path / "loo_paper"
    res = root / "base" / "042" / "results" / "d_last_lsqr.yaml"
    res.parent.mkdir(parents=True)
    res.write_text("AbsRel: 5.0\n")
    write_sweep_table(root, ["AbsRel"], wandb={"project": "kbr"})
    runs = list((root / "wandb").glob("offline-run-*"))
    rid = (root / SUMMARY_RUN_ID_FILE).read_text().strip()
    assert len(runs) == 1 and rid in runs[0].name
    write_sweep_table(root, ["AbsRel"], wandb={"project": "kbr"})            # unchanged: not logged again
    assert len(list((root / "wandb").glob("offline-run-*"))) == 1
    clean_env.setenv("WANDB_MODE", "disabled")
    write_sweep_table(root, ["AbsRel"], wandb={"project": "kbr"}, )
    assert len(list((root / "wandb").glob("offline-run-*"))) == 1


def test_wandb_sweep_is_the_paper_leave_one_out_grid():
    from wandb.sdk.launch.sweeps.utils import create_sweep_command, create_sweep_command_args

    from kbr.config import CONFIG_DIR, compose_config

    sweep = yaml.safe_load((ROOT / "sweeps" / "leave_one_out.yaml").read_text())
    assert sweep["program"] == "train.py" and (ROOT / sweep["program"]).is_file()
    assert sweep["method"] == "grid" and sweep["project"] == "kbr"
    params = sweep["parameters"]
    assert set(params) == {"+experiment", "seed"}
    assert math.prod(len(p["values"]) for p in params.values()) == 18
    assert params["seed"]["values"] == [42, 195, 335]
    assert len(params["+experiment"]["values"]) == 6
    for exp in params["+experiment"]["values"]:
        assert (CONFIG_DIR / "experiment" / f"{exp}.yaml").is_file(), exp
    assert "preset=paper" in sweep["command"] and "${args_no_hyphens}" in sweep["command"]
    # What an agent runs for one grid point (wandb's own macro expansion), and that Hydra takes it.
    args = create_sweep_command_args({"args": {"+experiment": {"value": "ablate_araug"}, "seed": {"value": 195}}})
    import os

    os.environ["WANDB_SWEEP_ID"] = "abc123"
    try:
        command = create_sweep_command(list(sweep["command"]))
    finally:
        del os.environ["WANDB_SWEEP_ID"]
    argv = [x for c in command for x in (args[c[2:-1]] if c == "${args_no_hyphens}" else [c])]
    assert argv[:4] == ["${env}", "python", "${program}", "preset=paper"]
    assert argv[-2:] == ["+experiment=ablate_araug", "seed=195"]
    overrides = [a for a in argv[3:] if (a != "preset=paper" or (CONFIG_DIR / "preset" / "paper.yaml").is_file())]
    cfg = compose_config(overrides, "/tmp/kbr-sweep-test")
    assert cfg.hydra.run.dir.endswith("wandb_sweeps/abc123/no_ar_aug/195")
    agents = (ROOT / "sweeps" / "agents.sbatch").read_text()
    assert "#SBATCH --array=0-17%" in agents and "wandb agent --count 1" in agents
