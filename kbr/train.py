"""The training job: one configuration trained (Lightning, wired from the config by ``_target_``), then
evaluated on its test split and the zero-shot datasets; what ``kbr-train`` runs for each job."""
from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from kbr.io import use_allocated_cpus

log = logging.getLogger("kbr.train")


def find_resume_checkpoint(cfg: DictConfig) -> str | None:
    from kbr.callbacks import find_resume_checkpoint as newest_readable

    if cfg.get("ckpt_path"):
        p = Path(cfg.ckpt_path)
        if not p.is_file():
            raise FileNotFoundError(f"ckpt_path '{p}' does not exist")
        return str(p)
    if not cfg.get("resume", True):
        return None
    last = newest_readable(Path(cfg.paths.output_dir) / "checkpoints")
    if last is not None:
        log.info("Resuming from %s", last)
    return str(last) if last is not None else None


def run(cfg: DictConfig) -> dict:
    """Train and evaluate one configuration; returns the test metrics per alignment (and per
    ``<dataset>/<alignment>`` for the zero-shot datasets of ``data.eval.datasets``)."""
    import lightning as L
    import torch
    from hydra.utils import instantiate

    from kbr.console import quiet_console
    from kbr.tracking import finish_run

    quiet_console()
    L.seed_everything(cfg.seed, workers=True)
    use_allocated_cpus()
    if cfg.get("keep_freed_memory", True):
        from kbr.malloc import keep_freed_memory

        keep_freed_memory()   # before the data-loader workers fork: they inherit it
    torch.set_float32_matmul_precision(cfg.get("matmul_precision", "highest"))
    if torch.backends.cudnn.is_available():
        # Off unless the trainer turns it on (trainer.benchmark; preset=paper: on, as the official code).
        torch.backends.cudnn.benchmark = False
    out_dir = Path(cfg.paths.output_dir)
    # AR-Aug is drawn by the training batch sampler and applied in the data-loader workers.
    datamodule = instantiate(cfg.data, _partial_=True)(ar_aug=instantiate(cfg.aug.aspect_ratio))
    resume = find_resume_checkpoint(cfg)
    init_from = cfg.get("init_from")
    if init_from:
        from omegaconf import open_dict

        with open_dict(cfg):   # the checkpoint brings the weights: no ImageNet download
            cfg.model.depth_net.pretrained = cfg.model.pose_net.pretrained = False
    model = instantiate(cfg.model, viz_dir=str(out_dir / "viz"), **cfg.loss)
    if init_from and resume is None:   # a resumed run's own checkpoint brings newer weights
        from kbr.checkpoints import init_weights_from

        log.info("initialised from %s: %s (strict, weights only)", init_from, init_weights_from(model, init_from))
    model.kbr_config = OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]),
                                              resolve=True)
    logger = instantiate(cfg.logger) if cfg.get("logger") else False
    try:
        results = fit_and_evaluate(cfg, model, datamodule, logger, out_dir, resume)
    except BaseException:
        finish_run(logger, exit_code=1)   # a failed job's W&B run is marked failed, never left open
        raise
    finish_run(logger)
    return results


REQUEUE_OWNERS = ("submitit", "scontrol", "lightning")


def slurm_plugins(cfg: DictConfig) -> list:
    """Exactly one component requeues a preempted or timed-out SLURM job (``slurm_requeue``):
    ``submitit`` (the launcher), ``scontrol`` (kbr itself after the warning's checkpoint: plain sbatch
    scripts such as docker/kbr.sbatch) or ``lightning``; Lightning's auto-requeue only for the last."""
    from lightning.pytorch.plugins.environments import SLURMEnvironment

    owner = cfg.get("slurm_requeue", "submitit")
    if owner not in REQUEUE_OWNERS:
        raise ValueError(f"slurm_requeue must be one of {', '.join(REQUEUE_OWNERS)}, got '{owner}'")
    if not SLURMEnvironment.detect():
        return []
    check_slurm_tasks(cfg.trainer.get("devices", 1), os.environ)
    return [SLURMEnvironment(auto_requeue=owner == "lightning")]


def check_slurm_tasks(devices, environ) -> None:
    """Lightning's SLURM environment takes the world size from SLURM's task count: with
    ``--ntasks-per-node=1`` and ``trainer.devices=4`` the run would silently train on one device."""
    tasks = environ.get("SLURM_NTASKS_PER_NODE") or environ.get("SLURM_TASKS_PER_NODE", "").split("(")[0]
    if not str(tasks).isdigit():
        nodes = int(environ.get("SLURM_JOB_NUM_NODES") or environ.get("SLURM_NNODES") or 1)
        total = environ.get("SLURM_NTASKS", "")
        tasks = int(total) // max(nodes, 1) if total.isdigit() else None
    if tasks is None or devices in (None, "auto", -1, "-1"):
        return
    wanted = len(devices) if isinstance(devices, (list, tuple)) else int(devices)
    if int(tasks) != wanted:
        raise ValueError(f"SLURM started {tasks} task(s) per node but trainer.devices={devices}: Lightning runs one "
                         f"task per device; submit with --ntasks-per-node={wanted} (hydra/launcher=slurm does), or "
                         f"set trainer.devices={tasks}")


def split_global_batch(global_batch: int, world: int, preferred: int) -> tuple[int, int]:
    """(per-device batch, gradient accumulation) with per-device x world x accumulation == global_batch,
    the per-device batch as large as it can be up to ``preferred``; ValueError naming the device counts
    that work when ``world`` does not divide ``global_batch``."""
    if global_batch < 1 or world < 1 or preferred < 1:
        raise ValueError(f"global_batch={global_batch}, world size {world}, data.batch_size={preferred}: all must be >= 1")
    if global_batch % world:
        fits = [d for d in range(1, global_batch + 1) if global_batch % d == 0]
        raise ValueError(f"global_batch={global_batch} cannot be split over {world} devices (trainer.devices x "
                         f"trainer.num_nodes): use {', '.join(map(str, fits))} devices, or global_batch=null and your own "
                         "data.batch_size and trainer.accumulate_grad_batches")
    per_rank = global_batch // world
    batch = max(d for d in range(1, min(preferred, per_rank) + 1) if per_rank % d == 0)
    return batch, per_rank // batch


def apply_global_batch(global_batch, trainer, datamodule) -> None:
    """``global_batch`` (preset=paper: 8, the paper's 4 x 2 accumulation): the per-device batch and the
    accumulation follow the world size, so 1, 2, 4 or 8 GPUs optimise the same way (same samples per
    step, same steps per epoch). None: the configured batch size and accumulation stay."""
    if global_batch is None:
        return
    world = int(trainer.num_devices) * int(trainer.num_nodes)
    batch, accumulate = split_global_batch(int(global_batch), world, int(datamodule.batch_size))
    datamodule.batch_size, trainer.accumulate_grad_batches = batch, accumulate


def fit_and_evaluate(cfg: DictConfig, model, datamodule, logger, out_dir: Path, resume: str | None) -> dict:
    from hydra.utils import instantiate

    from kbr.callbacks import BatchPlanLog, DataWaitLog
    from kbr.eval.evaluate import evaluate_network, write_results

    callbacks = [instantiate(c) for c in cfg.get("callbacks", {}).values() if c is not None]
    plugins = [instantiate(p) for p in cfg.trainer.get("plugins", [])] + slurm_plugins(cfg)
    trainer = instantiate(cfg.trainer, logger=logger, callbacks=[*callbacks, BatchPlanLog(), DataWaitLog()],
                          plugins=plugins, default_root_dir=str(out_dir))
    apply_global_batch(cfg.get("global_batch"), trainer, datamodule)
    if logger:
        logger.log_hyperparams(OmegaConf.to_container(cfg, resolve=True))
    # Our own checkpoints hold RNG states and the run config, not only tensors.
    trainer.fit(model, datamodule=datamodule, ckpt_path=resume, weights_only=False)

    results = {}
    zero_shot = list(datamodule.eval_cfg.get("datasets", []) or [])
    if datamodule.test_mode is not None and datamodule.name in zero_shot:
        # Same results file as the built-in test-split evaluation below: that one is kept.
        log.warning("'%s' is evaluated on its own test split; not again zero-shot", datamodule.name)
        zero_shot.remove(datamodule.name)
    if cfg.get("evaluate", True) and trainer.is_global_zero and zero_shot:
        zs = evaluate_zero_shot(cfg, out_dir, zero_shot, list(datamodule.eval_cfg.get("aligns", ["lsqr"])))
        results.update(zs)
        if logger and hasattr(logger, "log_metrics") and zs:
            # At the last step (no step: the CSV logger would take its row count, a point off the curve).
            logger.log_metrics({f"zero_shot/{key}/{m}": v for key, ms in zs.items() for m, v in ms.items()},
                               step=trainer.global_step)
    if cfg.get("evaluate", True) and datamodule.test_mode is None:
        if not zero_shot:
            log.info("data '%s' has no test split with ground truth: evaluate with kbr-eval", datamodule.name)
    elif cfg.get("evaluate", True) and trainer.is_global_zero:
        ev = datamodule.eval_cfg
        device = next(model.depth_net.parameters()).device
        results = evaluate_network(model.depth_net, datamodule.test_items(), n_pixels=int(ev.get("n_pixels", 384 * 640)),
                                   aligns=tuple(ev.get("aligns", ("lsqr", "median"))),
                                   min_depth=float(ev.get("min_depth", 1e-3)), max_depth=float(ev.get("max_depth", 100)),
                                   device=device)
        for align, metrics in results.items():
            path = write_results(metrics, out_dir / "results" / f"{datamodule.name}_last_{align}.yaml")
            log.info("wrote %s", path)
        print(format_results(results, datamodule.name))
        before = untrained_line(callbacks, datamodule.name, trainer.global_step)
        if before:
            print(before)
        write_test_panel(model.depth_net, datamodule.test_items(), out_dir / "viz" / "test_frames.png",
                         n_pixels=int(ev.get("n_pixels", 384 * 640)), device=device)
        if logger and hasattr(logger, "log_metrics"):
            logger.log_metrics({f"test/{a}/{k}": v for a, m in results.items() for k, v in m.items()},
                               step=trainer.global_step)
    if logger and hasattr(logger, "save"):
        logger.save()   # the CSV logger wrote metrics.csv at the end of fit: the final metrics were never saved
    return results


def write_test_panel(depth_net, items, path: Path, n_pixels: int, device, n: int = 4) -> Path | None:
    """``viz/test_frames.png``: image | predicted disparity | ground-truth disparity for the first ``n``
    test frames, the same frames for every run (kbr-report sets the variants side by side). A failure
    is logged: the results are written already."""
    import itertools

    from kbr.eval.evaluate import predict_disparity
    from kbr.viz import prediction_panel, save_png

    try:
        was_training = depth_net.training
        depth_net.eval()
        try:
            rows = [(it["image"], predict_disparity(depth_net, it["image"], n_pixels, device), it.get("depth"))
                    for it in itertools.islice(items, n)]
        finally:
            depth_net.train(was_training)
        if not rows:
            return None
        save_png(prediction_panel(rows), path)
        return path
    except Exception as e:  # noqa: BLE001 - a picture must not fail a finished run
        log.error("could not write the test-frame panel %s: %s", path, e)
        return None


def evaluate_zero_shot(cfg: DictConfig, out_dir: Path, datasets: list[str], aligns: list[str]) -> dict:
    """``kbr-eval ckpt=<out>/checkpoints/last.ckpt eval=<name>`` for each name, in this process.

    The conf/eval files are read directly (not through a second Hydra compose, which would reset
    the running multirun's Hydra state). A dataset that is missing or fails is logged and skipped:
    a finished training run is never lost to an evaluation problem.
    """
    from kbr.eval.pipeline import dataset_eval_config, evaluate_checkpoint

    ckpt = out_dir / "checkpoints" / "last.ckpt"
    if not ckpt.is_file():
        log.error("no %s to evaluate", ckpt)
        return {}
    paths = OmegaConf.to_container(cfg.paths, resolve=True)
    written = {}
    for name in datasets:
        try:   # the kbr-eval defaults (device, batch size, targets folder, ...) from their one place
            ecfg = dataset_eval_config(name, paths, ckpt=str(ckpt), align=aligns)
        except FileNotFoundError as e:
            log.error("%s", e)
            continue
        try:
            for align, metrics in evaluate_checkpoint(ecfg).items():
                written[f"{name}/{align}"] = metrics
        except Exception as e:  # noqa: BLE001 - logged with its message, the run stays valid
            log.error("zero-shot evaluation on %s skipped: %s", name, e)
    return written


def untrained_line(callbacks: list, name: str, step: int) -> str | None:
    """What the final AbsRel means: the learning curve's (``PeriodicEval``) last evaluation, of the final
    weights, against its first, of the same networks before training, on the same test images (the
    demo; nothing on a resumed run, whose curve started earlier)."""
    from kbr.periodic_eval import PeriodicEval

    for cb in callbacks:
        if not isinstance(cb, PeriodicEval) or cb.last_step != step:
            continue
        start, last = (cb.start_results or {}).get(name), cb.last_results.get(name)
        if not start or not last:
            continue
        parts = [f"{a} {last[a]['AbsRel']:.1f} against {start[a]['AbsRel']:.1f} ({last[a]['AbsRel'] / start[a]['AbsRel']:.2f}x)"
                 for a in last if a in start and "AbsRel" in last[a]]
        if parts:
            return (f"AbsRel after training against the same networks before it (step 0), on the learning curve's "
                    f"test images (the first {cb.n_images} at most): {'; '.join(parts)}. Lower is better; 1.00x: nothing learned.")
    return None


def format_results(results: dict, name: str) -> str:
    keys = ["AbsRel", "SqRel", "RMSE", "LogRMSE", r"$\delta_{.25}$", r"$\delta_{.25^2}$", r"$\delta_{.25^3}$"]
    lines = [f"Test metrics on '{name}' (AbsRel/SqRel/LogRMSE/δ in %, RMSE in m):",
             "align   " + " ".join(f"{short:>10}" for short in (k.replace("$", "").replace("\\delta_", "d") for k in keys))]
    for a, m in results.items():
        lines.append(f"{a:<8}" + " ".join(f"{m[k]:>10.3f}" for k in keys))
    return "\n".join(lines)


@contextlib.contextmanager
def ddp_children_run_this_job():
    """Inside a multirun job, make Lightning's DDP launcher start this job's other ranks, not the sweep.

    Lightning starts ranks 1..N-1 as ``sys.argv`` plus ``hydra.run.dir=<HydraConfig run.dir>``: in a
    multirun that argv holds ``-m`` and every sweep value, so each child would launch the whole
    sweep again, into new folders. During the job, the argv becomes this job's own overrides (one
    value per key, no ``-m``) and run.dir its output folder: the children join it as single runs
    (no sweep callbacks, no .hydra/ rewrite) and write nothing elsewhere.
    """
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict, read_write

    from kbr.tracking import is_multirun

    if not HydraConfig.initialized() or not is_multirun(HydraConfig.get().mode):
        yield
        return
    hc = HydraConfig.get()
    argv, environ = list(sys.argv), dict(os.environ)
    sys.argv = [argv[0], *hc.overrides.task]
    with read_write(hc), open_dict(hc):   # the next job sets a fresh HydraConfig
        hc.run.dir = hc.runtime.output_dir
    try:
        yield
    finally:
        sys.argv = argv
        # The next job of this process starts its own ranks: close this job's process group and
        # forget the rendezvous variables (MASTER_PORT, WORLD_SIZE, ...) Lightning set for it.
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
        for key in set(os.environ) - set(environ):
            del os.environ[key]
        os.environ.update(environ)
