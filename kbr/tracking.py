"""W&B set-up: one run per job (across requeues), sweep grouping, modes, the sweep's summary table.

Modes (:func:`resolve_mode`), checked in this order:

1. ``WANDB_MODE=disabled`` (or ``WANDB_DISABLED=true``): nothing is logged;
2. ``WANDB_MODE=offline`` (``dryrun``): offline, even when an API key exists (cluster nodes
   without internet; ``wandb sync <save_dir>/wandb/offline-run-*`` later);
3. ``WANDB_MODE=online``: online;
4. no mode set: online when credentials exist for the W&B host, else offline with a warning.
   Credentials: ``WANDB_API_KEY``, ``WANDB_IDENTITY_TOKEN_FILE``, or a netrc entry (``$NETRC``,
   ``~/.netrc``, ``~/_netrc``) for the host of ``WANDB_BASE_URL`` (else the ``base_url`` of
   ``wandb login --host``'s settings file, else ``https://api.wandb.ai``): self-hosted servers work.

Run identity (:func:`make_wandb_logger`):

- the run id lives in ``<save_dir>/wandb_run_id`` (created once, atomically, first writer wins):
  a requeued or restarted job resumes the same run (``resume="allow"``). An explicit ``id``
  wins; in a single run (not a Hydra multirun) so does ``WANDB_RUN_ID`` (set by ``wandb agent``);
- group: the sweep. In a Hydra multirun the name of the sweep folder (``hydra.sweep.dir``, by
  default its launch time ``2026-12-12_10-00-00``; name the folder to name the group); in a run
  started by ``wandb agent`` the W&B sweep id (``WANDB_SWEEP_ID``, also the name of its folder
  ``wandb_sweeps/<id>``); in a single run the configured ``group`` (the experiment's);
- job type: the variant (``base``, ``no_ar_aug``, ...): "group by job type" gives per-variant
  mean ± std curves over seeds;
- tags: ``tags`` plus ``key:value`` from ``config_for_tags`` (variant, seed, experiment group,
  preset/model/data choices; a mapping such as ``method`` becomes ``name:on/off`` per toggle).
"""
from __future__ import annotations

import configparser
import logging
import netrc
import os
import secrets
import string
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from kbr.io import temporary_path

log = logging.getLogger(__name__)

DEFAULT_BASE_URL = "https://api.wandb.ai"
RUN_ID_FILE = "wandb_run_id"
SUMMARY_RUN_ID_FILE = "wandb_summary_run_id"
SUMMARY_HASH_FILE = ".wandb_summary_logged"
MAX_TAG_LEN = 64


# --- modes and credentials -----------------------------------------------------------------------
def wandb_base_url() -> str:
    """``WANDB_BASE_URL``, else ``base_url`` in W&B's settings file, else the public cloud."""
    if url := os.environ.get("WANDB_BASE_URL", "").strip():
        return url
    cfg_dir = Path(os.environ.get("WANDB_CONFIG_DIR") or Path.home() / ".config" / "wandb")
    settings = cfg_dir / "settings"
    if settings.is_file():
        parser = configparser.ConfigParser()
        try:
            parser.read(settings)
            if url := parser.get("default", "base_url", fallback="").strip():
                return url
        except configparser.Error:
            pass
    return DEFAULT_BASE_URL


def _netrc_path() -> Path:
    if env := os.environ.get("NETRC"):
        return Path(env).expanduser()
    for name in (".netrc", "_netrc"):
        if (p := Path.home() / name).exists():
            return p
    return Path.home() / ".netrc"


def has_wandb_credentials(base_url: str | None = None) -> bool:
    """Whether W&B would find credentials for ``base_url`` (default :func:`wandb_base_url`)
    without asking: an API key or identity token in the environment, or a netrc entry for the host."""
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_IDENTITY_TOKEN_FILE"):
        return True
    parts = urlsplit(base_url or wandb_base_url())
    hosts = [h for h in (parts.netloc, parts.hostname) if h]
    try:
        rc = netrc.netrc(str(_netrc_path()))
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False
    for h in hosts:
        auth = rc.authenticators(h)
        if auth and auth[2]:
            return True
    return False


def resolve_mode(where: str | Path | None = None) -> str:
    """``online``, ``offline`` or ``disabled`` (see the module docstring)."""
    mode = os.environ.get("WANDB_MODE", "").strip().lower()
    if mode == "disabled" or os.environ.get("WANDB_DISABLED", "").strip().lower() in ("1", "true", "yes"):
        return "disabled"
    if mode in ("offline", "dryrun"):
        return "offline"
    if mode in ("online", "run"):
        return "online"
    if has_wandb_credentials():
        return "online"
    log.warning("No W&B credentials for %s (WANDB_API_KEY, or `wandb login`'s netrc entry): logging offline "
                "to %s. Sync later with `wandb sync`.", wandb_base_url(), where or ".")
    return "offline"


# --- identity: id, group, tags -------------------------------------------------------------------
def new_run_id(n: int = 8) -> str:
    alphabet = string.ascii_lowercase + string.digits
    return "".join(secrets.choice(alphabet) for _ in range(n))


def stored_run_id(folder: str | Path, filename: str = RUN_ID_FILE, run_id: str | None = None) -> str:
    """The run id kept in ``folder/filename``. Created atomically when absent (``run_id`` or a
    new one): of two processes creating it at once, both end up with the first one's id. An
    explicit ``run_id`` different from the stored one replaces it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / filename
    if path.is_file():
        stored = path.read_text().strip()
        if stored and (run_id is None or run_id == stored):
            return stored
    rid = run_id or new_run_id()
    tmp = temporary_path(path)
    tmp.write_text(rid + "\n")
    try:
        if run_id is not None and path.is_file():
            os.replace(tmp, path)          # an explicit id wins
        else:
            try:
                os.link(tmp, path)         # fails if another process created it meanwhile
            except FileExistsError:
                pass
            except OSError:                # no hard links here: rename (last writer wins)
                os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path.read_text().strip()


def is_multirun(run_mode: Any) -> bool:
    """True for Hydra's ``RunMode.MULTIRUN`` (or the strings ``MULTIRUN`` / ``RunMode.MULTIRUN``)."""
    return run_mode is not None and str(getattr(run_mode, "name", run_mode)).rsplit(".", 1)[-1].upper() == "MULTIRUN"


def sweep_group(sweep_dir: str | Path) -> str:
    """W&B group of a Hydra multirun: the sweep folder's name."""
    return Path(str(sweep_dir)).name


def in_sweep(save_dir: str | Path, sweep_dir: str | Path | None, run_mode: Any = None) -> bool:
    """Whether the job folder belongs to a Hydra multirun: ``run_mode`` when given, else whether
    ``save_dir`` lies inside ``sweep_dir`` (a multirun's job folders are ``<sweep dir>/<subdir>``)."""
    if run_mode is not None:
        return is_multirun(run_mode)
    if not sweep_dir:
        return False
    try:
        Path(str(save_dir)).resolve().relative_to(Path(str(sweep_dir)).resolve())
    except ValueError:
        return False
    return True


def run_group(group: str | None, sweep_dir: str | Path | None = None, run_mode: Any = None) -> str | None:
    """The sweep folder's name in a Hydra multirun; the W&B sweep id in a run started by
    ``wandb agent`` (whose run folder, in ``sweeps/leave_one_out.yaml``, is
    ``wandb_sweeps/<sweep id>/<variant>/<seed>``); else ``group``."""
    if is_multirun(run_mode) and sweep_dir:
        return sweep_group(sweep_dir)
    if os.environ.get("WANDB_SWEEP_ID"):
        return os.environ["WANDB_SWEEP_ID"]
    return group


def make_tags(tags: list | tuple | None = None, config_for_tags: Mapping | None = None) -> list[str]:
    """``tags`` plus ``key:value`` per entry of ``config_for_tags`` (None values skipped; a
    mapping value gives ``name:on``/``name:off`` for booleans, ``name:value`` otherwise);
    deduplicated, in order, each at most 64 characters (W&B's limit)."""
    out = [str(t) for t in (tags or []) if t is not None and str(t) != ""]
    for key, value in (config_for_tags or {}).items():
        if value is None:
            continue
        if isinstance(value, Mapping):
            for k, v in value.items():
                if v is not None:
                    out.append(f"{k}:{('on' if v else 'off') if isinstance(v, bool) else v}")
        elif isinstance(value, bool):
            out.append(f"{key}:{'on' if value else 'off'}")
        else:
            out.append(f"{key}:{value}")
    return list(dict.fromkeys(t[:MAX_TAG_LEN] for t in out))


def make_wandb_logger(save_dir: str | Path = ".", project: str = "kbr", group: str | None = None,
                      job_type: str | None = None, name: str | None = None, tags: list | None = None,
                      config_for_tags: Mapping | None = None, sweep_dir: str | Path | None = None,
                      run_mode: Any = None, id: str | None = None, entity: str | None = None,
                      **kwargs: Any):
    """A Lightning ``WandbLogger`` for one job, with the mode, id, group, job type and tags of the
    module docstring. ``save_dir`` is the job folder (the id file and ``wandb/`` go there);
    ``sweep_dir`` is Hydra's (``${hydra:sweep.dir}``): the job is part of a multirun when
    ``save_dir`` lies inside it (or when ``run_mode`` says ``MULTIRUN``, if given). Other
    keyword arguments go to ``WandbLogger``/``wandb.init`` (``log_model``, ``notes``, ...)."""
    from lightning.pytorch.loggers import WandbLogger

    save_dir = Path(str(save_dir))
    save_dir.mkdir(parents=True, exist_ok=True)
    mode = resolve_mode(save_dir)
    run_mode = "MULTIRUN" if in_sweep(save_dir, sweep_dir, run_mode) else "RUN"
    if mode != "disabled":
        explicit = id
        if explicit is None and not is_multirun(run_mode):
            explicit = os.environ.get("WANDB_RUN_ID") or None
        elif os.environ.get("WANDB_RUN_ID") and is_multirun(run_mode):
            log.warning("WANDB_RUN_ID is set but ignored in a multirun (every job gets its own run)")
        id = stored_run_id(save_dir, RUN_ID_FILE, explicit)
    if kwargs.get("offline"):       # Lightning's flag would set WANDB_MODE process-wide: use mode=
        kwargs.pop("offline")
        mode = "offline" if mode != "disabled" else mode
    kwargs.setdefault("resume", "allow")
    logger = WandbLogger(name=name, save_dir=str(save_dir), id=id, project=project, entity=entity,
                         group=run_group(group, sweep_dir, run_mode), job_type=job_type,
                         tags=make_tags(tags, config_for_tags), mode=mode, **kwargs)
    # Lightning always passes wandb.init an `anonymous` setting (None unless asked for), which this W&B
    # version warns has no effect: pass it only when it was asked for.
    init = getattr(logger, "_wandb_init", None)
    if isinstance(init, dict) and init.get("anonymous") is None:
        init.pop("anonymous", None)
    return logger


def finish_run(logger: Any = None, exit_code: int | None = None) -> None:
    """Finish the W&B run of ``logger`` (a ``WandbLogger``) if it started one; with no logger,
    the current ``wandb.run`` if any. Safe when no run exists, when ``logger`` is another kind of
    logger (nothing happens) and when W&B was never imported. ``exit_code=1`` marks it failed."""
    if logger is not None and logger is not False and type(logger).__name__ != "WandbLogger":
        return
    wandb = sys.modules.get("wandb")
    if wandb is None:
        return
    run = getattr(logger, "_experiment", None) if logger else getattr(wandb, "run", None)
    if run is None:
        return
    try:
        run.finish(exit_code=exit_code)
    except Exception as e:  # noqa: BLE001 - finishing must not hide the job's own outcome
        log.warning("could not finish the W&B run: %s", e)
