"""The sweep's Rank/Δ table on W&B: one summary run per sweep folder (job type ``summary``, the sweep's
group), logged again only when the table changed."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

from kbr.io import atomic_write_text
from kbr.tracking import SUMMARY_HASH_FILE, SUMMARY_RUN_ID_FILE, resolve_mode, stored_run_id, sweep_group


def table_rows(table) -> tuple[list[str], list[list]]:
    """Columns and rows of a :class:`kbr.sweep.table.Table` for ``wandb.Table`` (None for no value)."""
    f = lambda x: None if x is None or not math.isfinite(float(x)) else float(x)
    cols = ["variant", "seeds", "Rank", "Delta"] + [f"{d}/{m}" for d, m in table.columns] + \
           [f"{d}/{m} std" for d, m in table.columns]
    rows = []
    for i, v in enumerate(table.variants):
        n = [int(x) for x in table.n_seeds[i]]
        rows.append([v, max(n) if n else 0, f(table.rank[i]), f(table.delta[i]), *map(f, table.mean[i]),
                     *map(f, table.std[i])])
    return cols, rows


def log_rank_delta(table, save_dir: str | Path, project: str = "kbr", entity: str | None = None,
                   group: str | None = None, name: str = "rank_delta", key: str = "rank_delta",
                   force: bool = False) -> str | None:
    """Log the Rank/Δ table (plus the missing list) to the sweep's summary run: job type
    ``summary``, group :func:`sweep_group` of ``save_dir`` (the sweep folder), its id kept in
    ``save_dir/wandb_summary_run_id`` so that every rebuild goes to the same run. Skipped when the
    table is unchanged since the last logged one (unless ``force``) or W&B is disabled. The run
    is finished in all cases. Returns the run id, or None when nothing was logged."""
    save_dir = Path(save_dir)
    mode = resolve_mode(save_dir)
    if mode == "disabled":
        return None
    cols, rows = table_rows(table)
    digest = hashlib.sha1(json.dumps([cols, rows, table.missing], default=str).encode()).hexdigest()
    mark = save_dir / SUMMARY_HASH_FILE
    if not force and mark.is_file() and mark.read_text().strip() == digest:
        return None
    import wandb

    run_id = stored_run_id(save_dir, SUMMARY_RUN_ID_FILE)
    run = wandb.init(project=project, entity=entity, group=group or sweep_group(save_dir), job_type="summary",
                     name=name, dir=str(save_dir), id=run_id, resume="allow", mode=mode)
    try:
        payload = {key: wandb.Table(columns=cols, data=rows)}
        if table.missing:
            payload[f"{key}/missing"] = wandb.Table(columns=["missing"], data=[[m] for m in table.missing])
        run.log(payload)
        run.summary[f"{key}/n_missing"] = len(table.missing)
    finally:
        run.finish()
    atomic_write_text(mark, digest + "\n")
    return run_id
