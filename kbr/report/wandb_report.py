"""The report's panels on W&B.

Two paths, one content:

- the summary run of the sweep (``kbr.sweep.summary``: job type ``summary``, the sweep's group) gets the
  figures as images and the significance tables (:func:`log_report_to_summary_run`), at the end of the
  sweep and with ``kbr-report --wandb``;
- a W&B *report* of the group (:func:`publish_report`, through ``wandb-workspaces``, W&B's maintained
  Reports API): the Rank/Δ table, the seed-spread and significance images, and line plots of the
  training curves grouped by variant with the seeds as a min-max band. Saving it needs network access
  and a login; the spec (:func:`report_spec`, plain JSON in the same block vocabulary) is written
  beside the page always, so what would be published can be read and tested offline.
"""
from __future__ import annotations

import json
from pathlib import Path

from kbr.io import atomic_write_text
from kbr.sweep.settings import sweep_settings
from kbr.tracking import sweep_group

SPEC_FILE = "wandb_report.json"
IMAGE_KEYS = {"seed_spread": "report/figure/seed_spread", "improvement": "report/figure/improvement",
              "critical_difference": "report/figure/critical_difference"}
TABLE_KEYS = {"improvement": "report/table/improvement", "ranks": "report/table/ranks"}


def report_spec(rep, project: str | None = None, entity: str | None = None) -> dict:
    """The W&B report of the sweep as JSON: title, the run set (the sweep's group, grouped by variant)
    and blocks (``H1``, ``P``, ``PanelGrid`` with ``LinePlot``/``MediaBrowser``/``WeavePanelSummaryTable``
    panels, named as in ``wandb_workspaces.reports.v2``)."""
    s = sweep_settings(rep.root)
    project = project or s.get("wandb_project") or "kbr"
    entity = entity or s.get("wandb_entity")
    group = sweep_group(rep.root)
    runset = {"entity": entity, "project": project, "filters": f"Group == '{group}'", "groupby": ["config.variant"]}
    lines = []
    if rep.improvements:
        lines.append("; ".join(f"{v}: P(better than {rep.table.baseline}) = {i.point:.2f} [{i.low:.2f}, {i.high:.2f}]"
                               for v, i in rep.improvements.items()))
    if rep.rank_test is not None:
        rt = rep.rank_test
        lines.append(f"Rank test over {rt.n_tasks} tasks: p = {rt.p_value:.3g}, critical difference {rt.cd:.2f}.")
    curves = ["train/loss", "val/loss", "K/fx", "K/fy", "K/cx", "K/cy"]
    blocks = [
        {"type": "H1", "text": f"Sweep {group}"},
        {"type": "P", "text": "Made by kbr-report from the sweep folder; the same panels as its HTML page."},
        {"type": "PanelGrid", "runsets": [runset], "panels": [
            {"type": "WeavePanelSummaryTable", "table_name": "rank_delta"},
            {"type": "MediaBrowser", "media_keys": [IMAGE_KEYS[k] for k in IMAGE_KEYS if k in rep.figures]},
            {"type": "WeavePanelSummaryTable", "table_name": TABLE_KEYS["improvement"]},
        ]},
        {"type": "P", "text": " ".join(lines) or "No significance statistics (fewer than two variants or seeds)."},
        {"type": "PanelGrid", "runsets": [runset], "panels": [
            {"type": "LinePlot", "title": k, "x": "Step", "y": [k], "groupby": "config.variant",
             "groupby_aggfunc": "mean", "groupby_rangefunc": "minmax"} for k in curves]},
    ]
    return {"entity": entity, "project": project, "title": f"kbr sweep {group}",
            "description": f"{len(rep.status)} jobs, {len(rep.own_rows)} variants", "group": group, "blocks": blocks}


def write_report_spec(rep, project: str | None = None, entity: str | None = None) -> Path:
    return atomic_write_text(Path(rep.out) / SPEC_FILE, json.dumps(report_spec(rep, project, entity), indent=2) + "\n")


def report_from_spec(spec: dict):
    """The ``wandb_workspaces`` Report object of a spec (built offline; ``.save()`` publishes it)."""
    import wandb_workspaces.reports.v2 as wr

    def block(b: dict):
        kind = b["type"]
        if kind in ("H1", "P"):
            return getattr(wr, kind)(b["text"])
        if kind == "PanelGrid":
            return wr.PanelGrid(runsets=[wr.Runset(**{k: v for k, v in rs.items() if v is not None})
                                         for rs in b["runsets"]],
                                panels=[getattr(wr, p["type"])(**{k: v for k, v in p.items() if k != "type"})
                                        for p in b["panels"]])
        raise ValueError(f"unknown block type '{kind}' in the W&B report spec")

    return wr.Report(entity=spec.get("entity") or "", project=spec["project"], title=spec["title"],
                     description=spec.get("description", ""), blocks=[block(b) for b in spec["blocks"]])


def publish_report(rep, spec_path: Path) -> str:
    """Log the panels to the summary run, then save the report; returns its URL."""
    log_report_to_summary_run(rep, force=True)
    report = report_from_spec(json.loads(Path(spec_path).read_text()))
    report.save()
    return report.url


def log_report_to_summary_run(rep, project: str | None = None, entity: str | None = None,
                              force: bool = False) -> str | None:
    """The figures (PNG) and the significance tables on the sweep's W&B summary run, which already
    holds the Rank/Δ table; nothing when W&B is disabled. Returns the run id."""
    from kbr.tracking import SUMMARY_RUN_ID_FILE, resolve_mode, stored_run_id

    root = Path(rep.root)
    mode = resolve_mode(root)
    if mode == "disabled" and not force:
        return None
    import wandb

    s = sweep_settings(root)
    run = wandb.init(project=project or s.get("wandb_project") or "kbr", entity=entity or s.get("wandb_entity"),
                     group=sweep_group(root), job_type="summary", name="rank_delta", dir=str(root),
                     id=stored_run_id(root, SUMMARY_RUN_ID_FILE), resume="allow", mode=mode)
    try:
        payload = {key: wandb.Image(str(Path(rep.out) / "figures" / f"{name}.png"))
                   for name, key in IMAGE_KEYS.items() if name in rep.figures}
        if rep.improvements:
            payload[TABLE_KEYS["improvement"]] = wandb.Table(
                columns=["variant", "p_improvement", "ci_low", "ci_high", "n_tasks", "decided"],
                data=[[v, i.point, i.low, i.high, i.n_tasks, i.decided] for v, i in rep.improvements.items()])
        if rep.rank_test is not None:
            rt = rep.rank_test
            payload[TABLE_KEYS["ranks"]] = wandb.Table(
                columns=["variant", "average_rank", "p_value", "critical_difference"],
                data=[[v, float(rt.avg_rank[i]), rt.p_value, rt.cd] for i, v in enumerate(rt.variants)])
        run.log(payload)
        return run.id
    finally:
        run.finish()
