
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
    model = instantiate(cfg.model, _partial_=True)(ar_aug=instantiate(cfg.aug.aspect_ratio))
    assert model.hparams.fwd_pose is fwd
    assert model.pose_net.learn_K is learn_k
    assert model.ar_aug.enabled is ar
    dm = instantiate(cfg.data)
    assert dm.randomize_supports is rand
    trainer_cfg = OmegaConf.to_container(cfg.trainer)
    assert trainer_cfg["_target_"] == "lightning.Trainer"


def test_paper_configuration_composes():
    cfg = compose_train(["+experiment=kbr", "model=kbr", "trainer=gpu"])
    assert cfg.model.depth_net.encoder == "convnext_base" and cfg.model.pose_net.encoder == "convnext_tiny"
    assert cfg.model.depth_net.pretrained and cfg.model.lr == 1e-4 and cfg.trainer.max_epochs == 60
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
    assert cfg.data.dataset.datasets.kitti.shape == [192, 640]
    aug = instantiate(cfg.aug.aspect_ratio)
    assert aug.ref_shape is None
    dm = instantiate(cfg.data)
    with pytest.raises(FileNotFoundError, match="slow_tv"):
        dm.setup("fit")


EVAL_RANGES = {"kitti_eigen_zhou": (100, [192, 640], None), "kitti_eigen_benchmark": (100, [192, 640], None),
               "mc": (100, [384, 640], None), "syns_val": (100, [192, 640], None), "syns_test": (100, [192, 640], None),
               "ddad": (250, [384, 640], None), "sintel": (100, [384, 640], None),
               "diode_indoors": (150, [384, 640], None), "diode_outdoor": (150, [384, 640], None),
               "nyud": (100, [384, 640], "nyud"), "tum": (100, [384, 640], None)}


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
