"""Where a sweep came from: ``<sweep>/.provenance.yaml`` with the command as typed, the code's git
commit and the start time, written when the multirun starts and read by ``kbr-report``'s Reproduce
section."""
from __future__ import annotations

import datetime as _dt
import logging
import shlex
import subprocess
import sys
from pathlib import Path

import yaml

from kbr.io import atomic_write_text

log = logging.getLogger(__name__)

PROVENANCE_FILE = ".provenance.yaml"


def git_commit(path: str | Path) -> str | None:
    """The commit of the checkout ``path`` is in, with ``-dirty`` when tracked files have uncommitted
    changes; None outside a git checkout (an installed wheel)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=path, capture_output=True, text=True, timeout=10,
                              check=False)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=path,
                               capture_output=True, text=True, timeout=10, check=False)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def record_provenance(root: str | Path, argv: list[str] | None = None) -> Path | None:
    """Write ``root/.provenance.yaml``; never stops a sweep (a failure is logged)."""
    argv = list(sys.argv if argv is None else argv)
    try:
        # `python train.py ...` as typed; a console script (kbr-train) by its name
        exe = ["python", argv[0]] if argv and argv[0].endswith(".py") else [Path(argv[0]).name] if argv else []
        info = {"command": shlex.join(exe + argv[1:]) if exe else None,
                "commit": git_commit(Path(__file__).resolve().parents[1]),
                "kbr_version": _version(),
                "started": _dt.datetime.now().isoformat(timespec="seconds")}
        return atomic_write_text(Path(root) / PROVENANCE_FILE, yaml.safe_dump(info, sort_keys=False))
    except Exception as e:  # noqa: BLE001 - bookkeeping
        log.warning("could not record the sweep's provenance: %s", e)
        return None


def _version() -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kbr")
    except PackageNotFoundError:
        return None


def provenance(root: str | Path) -> dict:
    """The recorded provenance of a sweep folder; {} when there is none."""
    f = Path(root) / PROVENANCE_FILE
    if not f.is_file():
        return {}
    try:
        data = yaml.safe_load(f.read_text())
    except (OSError, yaml.YAMLError):
        return {}
    return data if isinstance(data, dict) else {}
