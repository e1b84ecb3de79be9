
import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf

from kbr.config import CONFIG_DIR, compose_config

EXPERIMENTS = ["kbr", "ablate_fwd_pose", "ablate_rand_supp", "ablate_learn_K", "ablate_araug", "ablate_all"]
TOGGLES = {  # (fwd_pose, rand_supp, learn_K, ar_aug, variant)
    "kbr": (False, True, True, True, "base"),
    "ablate_fwd_pose": (True, True, True, True, "fwd"),
    "ablate_rand_supp": (False, False, True, True, "no_rand_supp"),
    "ablate_learn_K": (False, True, False, True, "no_learn_K"),
    "ablate_araug": (False, True, True, False, "no_ar_aug"),
    "ablate_all": (True, False, False, False, "none"),
}


def compose_train(overrides, out_dir="/tmp/kbr-test-out"):
    return compose_config(overrides, out_dir)


def test_experiment_not_in_defaults():
    """`+experiment=X` only works while `experiment` is absent from the defaults list."""
    raw = OmegaConf.load(CONFIG_DIR / "train.yaml")
    assert not any("experiment" in str(d) for d in raw.defaults)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_instantiates(name):
    cfg = compose_train([f"+experiment={name}", "model.depth_net.encoder=test_resnet",
                         "model.pose_net.encoder=test_resnet"])
    fwd, rand, learn_k, ar, variant = TOGGLES[name]
    assert (cfg.method.fwd_pose, cfg.method.rand_supp, cfg.method.learn_K, cfg.method.ar_aug) == (fwd, rand, learn_k, ar)
    assert cfg.variant == variant and cfg.group == name
    model = instantiate(cfg.model)
    assert model.hparams.fwd_pose is fwd
    assert model.pose_net.learn_K is learn_k
    aug = instantiate(cfg.aug.aspect_ratio)
    assert aug.enabled is ar
    dm = instantiate(cfg.data, _partial_=True)(ar_aug=aug)
    assert dm.randomize_supports is rand and dm.ar_aug is aug
    trainer_cfg = OmegaConf.to_container(cfg.trainer)
    assert trainer_cfg["_target_"] == "lightning.Trainer"


def test_paper_preset_resolves_to_the_official_recipe():
    """One override selects the paper's scale; every value the official code trained with is pinned."""
    cfg = compose_train(["+experiment=kbr", "preset=paper"])
    m, d, t = cfg.model, cfg.data, cfg.trainer
    # Networks: ImageNet-1k ConvNeXt-B / ConvNeXt-T (tags pinned), learned K, forward-free pose.
    assert (m.depth_net.encoder, m.pose_net.encoder) == ("convnext_base.fb_in1k", "convnext_tiny.fb_in1k")
    assert m.depth_net.pretrained and m.pose_net.pretrained and m.pose_net.learn_K and not m.fwd_pose
    assert (m.min_depth, m.max_depth, m.ssim_weight if "ssim_weight" in m else cfg.loss.ssim_weight) == (0.1, 100.0, 0.85)
    assert cfg.loss.smooth_weight == 0.001 and cfg.loss.use_min and cfg.loss.automask
    assert cfg.loss.mask_out_of_view is False       # the official loss lets border-clamped samples compete
    # Optimiser and schedule: AdamW 1e-4 / 1e-3, x0.1 -> x1 over 4 epochs, x0.1 from epoch 40, per epoch.
    assert (m.lr, m.weight_decay) == (1e-4, 1e-3)
    assert dict(m.scheduler) == {"interval": "epoch", "warmup": 4, "warmup_start": 0.1, "step_size": 40, "gamma": 0.1}
    assert (t.max_epochs, t.precision, t.accelerator) == (60, 32, "gpu")
    # The official batch 4 x 2 accumulated on one GPU, derived from the global batch at start.
    from kbr.train import split_global_batch

    assert cfg.global_batch == 8 and split_global_batch(cfg.global_batch, 1, cfg.data.batch_size) == (4, 2)
    assert t.limit_val_batches == 200 and cfg.checkpoint_every_n_steps == 1000
    # Data: the 30k/15k/15k mix, batch 4, full-resolution frames, AR-Aug p = 0.7 in a 384x640 budget.
    assert d.name == "kbr_mix" and d.batch_size == 4 and dict(d.samples_per_epoch) == {
        "slow_tv": 30000, "mannequin": 15000, "kitti": 15000}
    assert d.replacement and d.interleave == "round_robin" and list(d.ref_shape) == [384, 640]
    ds = d.dataset.datasets
    assert [list(ds[k].shape) for k in ("slow_tv", "mannequin", "kitti")] == [[720, 1280], [720, 1280], [376, 1242]]
    assert [list(ds[k].val_shape) for k in ("slow_tv", "mannequin", "kitti")] == [[384, 640], [384, 640], [192, 640]]
    assert dict(ds.slow_tv.max_offset) == {"natural": 5, "underwater": 5, "driving": 1} and ds.mannequin.max_offset == 5
    aug = cfg.aug.aspect_ratio
    assert (aug.p, aug.min_coverage, aug.max_coverage, aug.crop_fraction, aug.multiple) == (0.7, 0.5, 1.0, 0.8, 32)
    jit = d.augment
    assert (jit.p_flip, jit.p_jitter) == (0.5, 0.5)
    assert cfg.recipe == "official" and m.convention == "official" and ds.kitti.convention == "official"
    # Zero-shot evaluation on the ablation table's datasets.
    assert list(d.eval.datasets) == ["kitti_eigen_zhou", "mc", "syns_val"]
    # Without AR-Aug the frames load at the training size, as the official ablation.
    noar = compose_train(["+experiment=ablate_araug", "preset=paper"])
    nds = noar.data.dataset.datasets
    assert [list(nds[k].shape) for k in ("slow_tv", "mannequin", "kitti")] == [[384, 640], [384, 640], [192, 640]]
    # `python train.py` stays the CPU demo; `recipe=corrected` switches every convention at once.
    demo = compose_train([])
    assert demo.model.depth_net.encoder == "resnet10t" and demo.data.name == "synthetic" and demo.trainer.accelerator == "cpu"
    # The demo's three scale-specific departures (README "The main job"); an experiment sets the toggles.
    assert demo.recipe == "corrected" and demo.model.convention == "corrected" and demo.method.ar_aug is False
    assert demo.loss.mask_out_of_view is True
    kbr_demo = compose_train(["+experiment=kbr"])
    assert kbr_demo.method.ar_aug is True and kbr_demo.recipe == "corrected"
    assert compose_train(["preset=paper"]).method.ar_aug is True
    corr = compose_train(["preset=paper", "recipe=corrected"])
    assert {corr.model.convention, corr.model.pose_net.convention, corr.aug.aspect_ratio.convention,
            corr.data.augment.convention, corr.data.dataset.datasets.slow_tv.convention} == {"corrected"}
    ddp = compose_train(["trainer=ddp"])
    assert ddp.trainer.strategy == "ddp" and ddp.trainer.use_distributed_sampler is False


def test_unknown_experiment_is_a_clear_error():
    with pytest.raises(Exception, match="nonexistent"):
        compose_train(["+experiment=nonexistent"])


def test_unknown_backbone_is_a_clear_error():
    from kbr.nets import DepthNet

    with pytest.raises(ValueError, match="Unknown backbone 'resnet_does_not_exist'"):
        DepthNet("resnet_does_not_exist", pretrained=False)


def test_pretrained_offline_fails_clearly(monkeypatch):
    import timm

    from kbr.nets import create_encoder

    def boom(*a, **k):
        raise OSError("network unreachable")

    monkeypatch.setattr(timm, "create_model", boom)
    with pytest.raises(RuntimeError, match="pretrained weights for 'resnet18'.*pretrained=false"):
        create_encoder("resnet18", pretrained=True)


def test_kbr_mix_composes_and_reports_missing_roots(tmp_path, monkeypatch):
    monkeypatch.setenv("KBR_DATA_DIR", str(tmp_path))
    cfg = compose_train(["+experiment=kbr", "data=kbr_mix", "model=kbr"])
    assert dict(cfg.data.samples_per_epoch) == {"slow_tv": 30000, "mannequin": 15000, "kitti": 15000}
    aug = instantiate(cfg.aug.aspect_ratio)
    assert aug.ref_shape == (384, 640)
    dm = instantiate(cfg.data, _partial_=True)(ar_aug=aug)
    with pytest.raises(FileNotFoundError, match="kitti_raw_sync"):   # the first dataset of the mix
        dm.setup("fit")


EVAL_RANGES = {"kitti_eigen_zhou": (100, [192, 640], None), "kitti_eigen_benchmark": (100, [192, 640], None),
               "mc": (100, [384, 640], None), "syns_val": (100, [192, 640], None), "syns_test": (100, [192, 640], None),
               "ddad": (250, [416, 640], None), "sintel": (100, [288, 640], None),
               "diode_indoors": (150, [480, 640], None), "diode_outdoor": (150, [480, 640], None),
               "nyud": (100, [480, 640], "nyud"), "tum": (100, [480, 640], None)}


@pytest.mark.parametrize("name", sorted(EVAL_RANGES))
def test_eval_configs(name, tmp_path):
    from kbr.eval.datasets import DatasetNotFound, instantiate_dataset

    cfg = compose_config([f"eval={name}", f"paths.data_dir={tmp_path}", "ckpt=x.ckpt"], tmp_path, config_name="evaluate")
    max_depth, shape, crop = EVAL_RANGES[name]
    assert (cfg.eval.name, cfg.eval.max_depth, list(cfg.eval.shape), cfg.eval.crop) == (name, max_depth, shape, crop)
    assert cfg.eval.min_depth == 0.001 and cfg.eval.targets == str(tmp_path / "targets" / f"{name}.npz")
    # Edge metrics only where the results files have them (SYNS-Patches); point clouds where K is exact.
    assert ("ibims" in cfg.eval.metrics) == name.startswith("syns")
    assert ("pointcloud" in cfg.eval.metrics) == (name not in ("diode_indoors", "diode_outdoor", "nyud", "tum"))
    with pytest.raises(DatasetNotFound, match=str(tmp_path)):
        instantiate_dataset(cfg.eval.dataset)


def test_slurm_launcher_without_plugin_says_what_to_install(monkeypatch):
    import sys

    from kbr.cli.train import missing_launcher_plugin

    assert missing_launcher_plugin(["hydra/launcher=slurm"]) is None            # installed here
    monkeypatch.setitem(sys.modules, "hydra_plugins.hydra_submitit_launcher", None)   # import now fails
    msg = missing_launcher_plugin(["+experiment=kbr", "hydra/launcher=slurm", "-m"])
    assert msg and 'pip install -e ".[slurm]"' in msg
    assert missing_launcher_plugin(["+experiment=kbr"]) is None


def test_slurm_launcher_resolves_tasks_from_the_trainer():
    cfg = compose_train(["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"])
    launcher = cfg.hydra.launcher
    assert (launcher.tasks_per_node, launcher.gpus_per_node, launcher.nodes) == (4, 4, 2)
    assert launcher.max_num_timeout > 0 and launcher.additional_parameters.requeue is True
    assert launcher.signal_delay_s >= 120 and cfg.slurm_requeue == "submitit"
    cpu = compose_train(["hydra/launcher=slurm"])
    assert (cpu.hydra.launcher.tasks_per_node, cpu.hydra.launcher.gpus_per_node) == (1, None)
    bad = compose_train(["hydra/launcher=slurm", "trainer=ddp"])                   # devices=-1
    with pytest.raises(Exception, match="trainer.devices"):
        _ = bad.hydra.launcher.tasks_per_node


def test_slurm_setup_lines_preload_the_allocator(tmp_path, monkeypatch):
    """The launcher's setup lines, run by a real shell as sbatch runs them, set LD_PRELOAD from
    KBR_ALLOCATOR (tcmalloc by default), and a typo fails the job script instead of training with
    another malloc."""
    import subprocess

    monkeypatch.delenv("KBR_ALLOCATOR", raising=False)
    lib = tmp_path / "libtcmalloc_minimal.so.4"
    lib.write_bytes(b"")
    setup = list(compose_train(["hydra/launcher=slurm"]).hydra.launcher.setup)
    assert setup[0] == "export KBR_ALLOCATOR=tcmalloc"

    def run(lines, **env):
        script = "\n".join([*lines, 'printf "%s" "${LD_PRELOAD-<unset>}"'])
        return subprocess.run(["sh", "-c", script], capture_output=True, text=True,
                              env={"PATH": "/usr/bin:/bin", "KBR_ALLOCATOR_LIB": str(lib), **env})

    r = run(setup)
    assert r.returncode == 0 and r.stdout == str(lib), r.stderr
    r = run(["export KBR_ALLOCATOR=glibc", *setup[1:]])
    assert r.returncode == 0 and r.stdout == "<unset>"
    r = run(["export KBR_ALLOCATOR=tcmallocc", *setup[1:]])
    assert r.returncode == 2 and "unknown KBR_ALLOCATOR='tcmallocc'" in r.stderr and not r.stdout
    r = run(setup, KBR_ALLOCATOR_LIB=str(tmp_path / "missing.so"))
    assert r.stdout == "<unset>" and "using glibc malloc" in r.stderr
