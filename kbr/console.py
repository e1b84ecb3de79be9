"""What a training job prints: each event once, and none of the lines a user cannot act on.

Lightning gives its loggers a console handler of its own ("INFO: ..."), and under Hydra the same
records also reach the root logger's handler ("[time][lightning...][INFO] - ..."): every Lightning
line came twice. With a root handler present (Hydra's, which also writes the job's log file)
Lightning's own handlers go. The filtered lines are advice for other setups (the ``srun`` hint on a
machine that has SLURM but runs the job outside it, Lightning's litlogger tip), third-party
deprecation notices, and W&B's note on a setting Lightning passes for it.
"""
from __future__ import annotations

import logging
import re
import warnings

LIGHTNING_LOGGERS = ("lightning.pytorch", "lightning.fabric", "lightning")

# (logger name, pattern) of log records dropped; (pattern) of Python warnings ignored.
NOISE_RECORDS = (
    ("lightning.pytorch.utilities.rank_zero", r"litlogger"),
    ("lightning.fabric.utilities.rank_zero", r"litlogger"),
)
NOISE_WARNINGS = (
    r"The `srun` command is available on your system but is not used",
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",
)


class DropMatching(logging.Filter):
    def __init__(self, pattern: str):
        super().__init__()
        self.pattern = re.compile(pattern)

    def filter(self, record: logging.LogRecord) -> bool:
        return not self.pattern.search(record.getMessage())


def quiet_console() -> None:
    """Idempotent: call once per process before the Trainer is built."""
    if logging.getLogger().handlers:
        for name in LIGHTNING_LOGGERS:
            lg = logging.getLogger(name)
            for h in list(lg.handlers):
                if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler):
                    lg.removeHandler(h)
            lg.propagate = True
    for name, pattern in NOISE_RECORDS:
        lg = logging.getLogger(name)
        if not any(isinstance(f, DropMatching) and f.pattern.pattern == pattern for f in lg.filters):
            lg.addFilter(DropMatching(pattern))
    for pattern in NOISE_WARNINGS:
        warnings.filterwarnings("ignore", message=pattern)
