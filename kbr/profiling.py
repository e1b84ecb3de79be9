"""Named regions of the training step, and the profiler's time per region, backward included.

The method marks its parts with ``region(name)`` (a ``torch.profiler.record_function``: a few
microseconds when no profiler runs). ``step_profile`` then splits a profiled step by region:
forward time is the self time of every op inside the innermost region around it; backward time is
each autograd node's time, credited to the region whose forward op created the node (the node and
that op share a sequence number), so "the backward of SSIM" is measurable although autograd runs
it outside any region.
"""
from __future__ import annotations

import contextlib
import functools
from collections import defaultdict
from typing import Callable, Iterable

import torch
from torch.profiler import record_function

__all__ = ["GROUPS", "OTHER", "PREFIX", "region", "labelled", "mark_module", "step_profile"]

PREFIX = "kbr::"
#: The training step's parts. Innermost wins: SSIM inside the photometric loss counts as ``ssim``.
GROUPS = (
    "depth_net",          # the depth network
    "pose_net",           # the pose network (encoder and pose head)
    "intrinsics_head",    # the focal and principal-point heads (K's assembly counts as pose_net)
    "view_synthesis",     # disparity upsampling, depth, back-projection, grid_sample
    "photometric",        # L1 and the weighting around SSIM
    "ssim",               # SSIM's moments and ratio
    "min_reprojection",   # the minimum (or mean) over supports
    "automask",           # the identity loss and its selection against the reprojection
    "smoothness",         # the edge-aware smoothness over scales
)
OTHER = "other"
_BACKWARD = "autograd::engine::evaluate_function: "


def region(name: str) -> record_function | contextlib.nullcontext:
    """``with region("ssim"): ...`` marks a part of the step for ``step_profile`` (nothing inside
    ``torch.compile``d code, where torch would ignore it with a warning)."""
    if name not in GROUPS:
        raise ValueError(f"unknown profiling region '{name}' (expected one of {', '.join(GROUPS)})")
    if torch.compiler.is_compiling():
        return contextlib.nullcontext()
    return record_function(PREFIX + name)


def labelled(fn: Callable, name: str) -> Callable:
    """``fn`` run inside ``region(name)``: marks another code base's function (the official probe)."""
    region(name)   # validates the name now, not at the first call

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with region(name):
            return fn(*args, **kwargs)

    return wrapper


def mark_module(module, name: str):
    """Every forward of ``module`` (any ``nn.Module``: a network, a head) inside ``region(name)``, by
    forward hooks; returns the hook handles (``.remove()`` them to unmark)."""
    region(name)
    open_regions: list = []

    def enter(mod, args):
        rf = region(name)
        rf.__enter__()
        open_regions.append(rf)

    def leave(mod, args, out):
        open_regions.pop().__exit__(None, None, None)

    return module.register_forward_pre_hook(enter), module.register_forward_hook(leave)


def _group_of(event) -> str:
    """The innermost ``kbr::`` region around a profiler event, or ``other``."""
    e = event.cpu_parent
    while e is not None:
        if e.name.startswith(PREFIX):
            return e.name[len(PREFIX):]
        e = e.cpu_parent
    return OTHER


def step_profile(events: Iterable, steps: int = 1) -> dict:
    """Per region, milliseconds per step of ``torch.profiler`` events (``prof.events()``):
    ``{"forward": {group: ms}, "backward": {group: ms}, "backward_ops": {group: {node: ms}},
    "forward_ops": {group: {op: ms}}}``, each group of GROUPS plus ``other``.

    Forward: self CPU time of every non-backward op, by its innermost region. Backward: the inclusive
    time of each top-level autograd node (``evaluate_function: XBackward0``), by the region of the
    forward op with the same sequence number (``other`` when that op ran outside every region).
    """
    events = list(events)
    in_backward = {id(e) for e in events if e.name.startswith(_BACKWARD)}
    seq_group: dict[tuple[int, int], str] = {}

    def under_backward(e) -> bool:
        """Children of a backward node are backward work too, whatever their own names."""
        while e is not None:
            if id(e) in in_backward:
                return True
            e = e.cpu_parent
        return False

    fwd, bwd = defaultdict(float), defaultdict(float)
    fwd_ops, bwd_ops = defaultdict(lambda: defaultdict(float)), defaultdict(lambda: defaultdict(float))
    backward_nodes = []
    for e in events:
        if e.name.startswith(PREFIX):
            continue
        if id(e) in in_backward:
            backward_nodes.append(e)
            continue
        if under_backward(e):
            continue
        g = _group_of(e)
        if e.sequence_nr >= 0:
            seq_group.setdefault((e.thread, e.sequence_nr), g)
        fwd[g] += e.self_cpu_time_total
        fwd_ops[g][e.name] += e.self_cpu_time_total
    for e in backward_nodes:
        # The engine runs CPU nodes on the thread that called backward(), usually the forward's own.
        g = seq_group.get((e.fwd_thread, e.sequence_nr)) or seq_group.get((e.thread, e.sequence_nr), OTHER)
        node = e.name[len(_BACKWARD):]
        bwd[g] += e.cpu_time_total
        bwd_ops[g][node] += e.cpu_time_total
    per = 1e-3 / max(steps, 1)   # microseconds -> ms per step
    names = [*GROUPS, OTHER]
    return {"forward": {g: fwd[g] * per for g in names}, "backward": {g: bwd[g] * per for g in names},
            "forward_ops": {g: {k: v * per for k, v in sorted(fwd_ops[g].items(), key=lambda kv: -kv[1])} for g in names},
            "backward_ops": {g: {k: v * per for k, v in sorted(bwd_ops[g].items(), key=lambda kv: -kv[1])} for g in names}}
