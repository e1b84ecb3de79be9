"""Learning curves with ground truth: the depth network evaluated during training, every N epochs,
on a fixed subset (the first n images) of the run's evaluation data, logged as
``zero_shot/<dataset>/<align>/<metric>`` against the global step (CSV logger, W&B).

A callback of its own, not part of ``kbr.module``: the method stays free of evaluation plumbing and
of Lightning's logger API. It must not change what is trained: a run with it and one without give
bit-identical weights (tests/test_periodic_eval.py). So every RNG stream the training reads is
restored afterwards, the network runs in eval mode (no BatchNorm statistics move) under
``torch.no_grad`` (not ``inference_mode``: its tensors cannot enter autograd later), and the training
data loaders and samplers are never touched (evaluation items are read by their own loaders).
"""
from __future__ import annotations

import contextlib
import itertools
import logging
import random
import time
from collections.abc import Callable, Iterator, Mapping, Sequence

import lightning as L
import numpy as np
import torch

log = logging.getLogger(__name__)

Results = dict[str, dict[str, float]]                       # align -> metric -> value
Evaluator = Callable[[torch.nn.Module, torch.device], Results]


@contextlib.contextmanager
def rng_untouched(device: torch.device) -> Iterator[None]:
    """Torch (CPU and ``device``'s CUDA stream), numpy and python ``random`` as they were on entry.
    A DataLoader draws its base seed from torch's global RNG even with no workers, so evaluation
    does draw. Only the training device's CUDA stream is forked: forking all would create a CUDA
    context on every visible GPU of a DDP rank."""
    np_state, py_state = np.random.get_state(), random.getstate()
    cuda = [torch.cuda.current_device() if device.index is None else device.index] if device.type == "cuda" else []
    try:
        with torch.random.fork_rng(devices=cuda):
            yield
    finally:
        np.random.set_state(np_state)
        random.setstate(py_state)


class PeriodicEval(L.Callback):
    """Evaluate ``pl_module.depth_net`` at the end of every ``every_n_epochs``-th training epoch (and at
    step 0 of a fresh run with ``at_start``, the curve's start) on the first ``n_images`` images of:

    - the datamodule's own test split (``test_items()``), as the final evaluation of kbr.train does
      (``evaluate_network``, the data's ``eval`` keys);
    - each zero-shot dataset of ``datamodule.eval_cfg["datasets"]`` (conf/eval/<name>.yaml read as
      kbr-eval reads it, ``paths`` resolving its folders): predicted at its network shape and scored
      per image as ``kbr-eval`` does, with its protocol, crop and depth range.

    A dataset missing on disk (or failing) is logged once and left out: a training run never dies
    of its evaluation data. Only the ``metrics`` groups the curves need are computed (the point-cloud
    and edge groups cost more per image than the prediction at this size). Global rank 0 evaluates
    and logs (``logger.log_metrics``, no collective); the other ranks do nothing and wait at the next
    collective, so keep an evaluation well under the process-group timeout (30 min).
    ``every_n_epochs`` null or 0: off.
    """

    def __init__(self, every_n_epochs: int | None = None, n_images: int = 100, paths: Mapping | None = None,
                 at_start: bool = True, batch_size: int = 8, metrics: Sequence[str] = ("eigen", "benchmark")):
        from omegaconf import OmegaConf

        self.every_n_epochs, self.n_images = int(every_n_epochs or 0), int(n_images)
        if self.every_n_epochs < 0 or self.n_images < 1:
            raise ValueError(f"every_n_epochs={every_n_epochs} (null or 0: off) and n_images={n_images} (>= 1)")
        # Resolved now: the conf/eval roots read ${paths.data_dir}, whatever config node was passed.
        self.paths = OmegaConf.to_container(paths, resolve=True) if OmegaConf.is_config(paths) else dict(paths or {})
        self.at_start, self.batch_size, self.metrics = bool(at_start), int(batch_size), tuple(metrics)
        self._sources: list[tuple[str, Evaluator]] | None = None   # built at the first evaluation
        # {dataset: {align: metrics}} of the evaluation at step 0 (the networks before training), for the
        # line the job prints beside its final test metrics; None on a resumed run.
        self.start_results: dict[str, dict[str, dict[str, float]]] | None = None
        self.last_results: dict[str, dict[str, dict[str, float]]] = {}   # the latest evaluation, as above
        self.last_step = -1

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.at_start and trainer.global_step == 0:   # a resumed run has its curve's start already
            self.evaluate(trainer, pl_module)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # current_epoch is still the epoch that just ended (0-based) in this hook.
        if self.every_n_epochs and (trainer.current_epoch + 1) % self.every_n_epochs == 0:
            self.evaluate(trainer, pl_module)

    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule) -> dict[str, float]:
        """Evaluate now and log; returns what was logged (empty on other ranks or when off)."""
        if not self.every_n_epochs or not trainer.is_global_zero or not trainer.loggers:
            return {}
        net, device = pl_module.depth_net, pl_module.device
        was_training, t0, logged = net.training, time.perf_counter(), {}
        with rng_untouched(device), torch.no_grad():
            try:
                net.eval()
                if self._sources is None:
                    self._sources = self._build_sources(trainer.datamodule, pl_module)
                for name, run in list(self._sources):
                    try:
                        results = run(net, device)
                    except Exception as e:  # noqa: BLE001 - logged once, the training goes on
                        log.error("periodic evaluation on %s failed, left out for the rest of the run: %s", name, e)
                        self._sources.remove((name, run))
                        continue
                    logged.update({f"zero_shot/{name}/{a}/{k}": v for a, ms in results.items() for k, v in ms.items()})
                    if trainer.global_step == 0:
                        self.start_results = {**(self.start_results or {}), name: results}
                    if self.last_step != trainer.global_step:
                        self.last_results, self.last_step = {}, trainer.global_step
                    self.last_results[name] = results
            finally:
                net.train(was_training)
        if logged:
            for logger in trainer.loggers:
                logger.log_metrics(logged, step=trainer.global_step)
            # The cost, to hold against the epoch's time (docs/configuration.md: at most ~5 %).
            log.info("periodic evaluation at step %d (%s): %.1f s", trainer.global_step,
                     ", ".join(n for n, _ in self._sources), time.perf_counter() - t0)
        return logged

    def _build_sources(self, dm, pl_module: L.LightningModule) -> list[tuple[str, Evaluator]]:
        ev = dict(getattr(dm, "eval_cfg", None) or {})
        zero_shot = list(ev.get("datasets") or [])
        sources: list[tuple[str, Evaluator]] = []
        if getattr(dm, "test_mode", None) is not None and hasattr(dm, "test_items"):
            sources.append((dm.name, self._test_split(dm, ev)))
            if dm.name in zero_shot:   # as the final evaluation: the data's own test split is the one kept
                zero_shot.remove(dm.name)
        for name in zero_shot:
            try:
                sources.append((name, self._zero_shot(name, ev, pl_module)))
            except Exception as e:  # noqa: BLE001 - DatasetNotFound names the folder and how to get it
                log.error("periodic evaluation: '%s' left out: %s", name, e)
        return sources

    def _test_split(self, dm, ev: dict) -> Evaluator:
        from kbr.eval.evaluate import evaluate_network

        kw = dict(n_pixels=int(ev.get("n_pixels", 384 * 640)), aligns=tuple(ev.get("aligns", ("lsqr", "median"))),
                  min_depth=float(ev.get("min_depth", 1e-3)), max_depth=float(ev.get("max_depth", 100)),
                  metrics=self.metrics, progress=False)

        def run(net: torch.nn.Module, device: torch.device) -> Results:
            return evaluate_network(net, itertools.islice(dm.test_items(), self.n_images), device=device, **kw)
        return run

    def _zero_shot(self, name: str, ev: dict, pl_module: L.LightningModule) -> Evaluator:
        from kbr.eval.datasets import instantiate_dataset
        from kbr.eval.evaluate import evaluate_image, mean_metrics
        from kbr.eval.pipeline import dataset_eval_config, network_shape, parse_align
        from kbr.eval.predict import predict_dataset, prediction_depth_range
        from kbr.eval.protocol import check_protocol

        cfg = dataset_eval_config(name, self.paths)
        protocol = check_protocol(str(cfg.get("protocol") or "official"))
        e = cfg.eval
        ds = instantiate_dataset(e.dataset, protocol=protocol)   # DatasetNotFound when it is not on disk
        ds.items = ds.items[: self.n_images]                     # a fixed prefix: the same images every time
        shape, crop = network_shape(e.shape), e.get("crop")
        aligns = [parse_align(str(a)) for a in ev.get("aligns", ["lsqr"])]
        lo, hi = float(e.min_depth), float(e.max_depth)
        groups = [m for m in e.metrics if m in self.metrics]
        depth_range = prediction_depth_range(protocol, getattr(pl_module, "kbr_config", None))

        def run(net: torch.nn.Module, device: torch.device) -> Results:
            pred = predict_dataset(net, ds, shape, device, batch_size=self.batch_size, num_workers=0, progress=False,
                                   protocol=protocol, depth_range=depth_range)
            per: dict = {a: [] for a in aligns}
            for i in range(len(ds)):   # ground truth loaded per evaluation: 100 KITTI maps are ~200 MB
                item = ds.load(i)
                for a in aligns:
                    per[a].append(evaluate_image(pred[i], item["depth"], a, lo, hi, groups, K=item.get("K"),
                                                 crop=crop, protocol=protocol))
            return {str(a): mean_metrics(v, protocol) for a, v in per.items()}
        return run
