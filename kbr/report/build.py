"""``kbr-report``'s work: read a sweep folder, compute the statistics, draw the figures, write the page,
the figures and the numbers behind them.

    DIR/index.html                 one self-contained page (figures inline as SVG, panels as data URIs)
    DIR/figures/<name>.{svg,png}   every figure
    DIR/data/<name>.csv            the numbers behind every figure and table
    DIR/wandb_report.json          the W&B report of the same panels (kbr.report.wandb_report)
"""
from __future__ import annotations

import argparse
import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kbr.io import atomic_write_text
from kbr.report import collect, figures, page, stats
from kbr.sweep.render import to_csv
from kbr.sweep.runs import discover_runs, expected_runs
from kbr.sweep.settings import resolve_settings
from kbr.sweep.table import Table, aggregate, short_name


class ReportError(ValueError):
    """A sweep folder the report cannot be built from; the message is one line for the user."""


@dataclass
class Report:
    root: Path
    out: Path
    settings: dict
    status: list[dict]                              # one per job: row, seed, state, detail
    table: Table | None = None
    seeds: collect.SeedValues | None = None
    ci: dict[tuple[str, int], tuple[float, float]] = field(default_factory=dict)
    improvements: dict[str, stats.Improvement] = field(default_factory=dict)
    rank_test: stats.RankTest | None = None
    rank_note: str = ""
    figures: dict[str, str] = field(default_factory=dict)       # name -> inline SVG
    panels: dict[str, list[tuple[str, Path]]] = field(default_factory=dict)   # row -> (seed, png)
    curves_found: dict[str, int] = field(default_factory=dict)  # what the training section drew
    notes: list[str] = field(default_factory=list)
    command: str | None = None
    commit: str | None = None
    config_keys: list[str] = field(default_factory=list)
    config_values: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def own_rows(self) -> list[str]:
        return [self.table.variants[i] for i in self.table.own] if self.table else []


def _settings(root: Path, **given) -> dict:
    ns = argparse.Namespace(root=str(root), wandb_project=None, **{k: given.get(k) for k in
                            ("datasets", "metrics", "ckpt", "align", "baseline", "with_published")})
    return resolve_settings(ns)


def job_status(root: Path, ckpt: str, align: str, datasets: list[str] | None) -> list[dict]:
    """Every job of the sweep as ``kbr-aggregate`` sees it: completed (results written), failed (with
    its error), running, incomplete (some results) or not started (expected by multirun.yaml)."""
    runs = discover_runs(root, ckpt, align)
    out = []
    for r in runs:
        st = r.status or {}
        state = str(st.get("status", "")).lower()
        wanted = datasets or sorted(r.results)
        have = [d for d in wanted if d in r.results]
        if state == "failed":
            kind, detail = "failed", str(st.get("error", "no message recorded"))
        elif have and len(have) == len(wanted):
            kind, detail = "completed", f"{len(have)} results files"
        elif have:
            kind, detail = "incomplete", "missing " + ", ".join(f"{d}_{ckpt}_{align}.yaml" for d in wanted if d not in have)
        elif state == "running":
            kind, detail = "running", f"started {st.get('started', '?')} on {st.get('host', '?')}"
        elif state == "completed":
            kind, detail = "missing", "job completed without writing results"
        else:
            kind, detail = "missing", "no results and no job status"
        out.append({"row": r.row, "seed": r.seed, "state": kind, "detail": detail, "dir": str(r.dir)})
    have = {(r.variant, r.seed) for r in runs}
    for variant, seed in sorted((expected_runs(root) or set()) - have):
        out.append({"row": variant, "seed": seed, "state": "not started", "detail": "expected by multirun.yaml",
                    "dir": ""})
    return out


def _oriented(x: np.ndarray, lower: bool) -> np.ndarray:
    return -x if lower else x


def compute_statistics(rep: Report, n_boot: int) -> None:
    t, sv = rep.table, rep.seeds
    rows = rep.own_rows
    for r in rows:
        for c in range(len(t.columns)):
            rep.ci[r, c] = stats.bootstrap_mean_ci(sv.cell(r, c), n_boot=n_boot)
    ref = t.baseline if t.baseline in rows else None
    tasks = [c for c in range(len(t.columns)) if t.ranked[c]]
    if ref is not None:
        for r in rows:
            if r != ref:
                xs = [_oriented(sv.cell(r, c), t.lower_is_better[c]) for c in tasks]
                ys = [_oriented(sv.cell(ref, c), t.lower_is_better[c]) for c in tasks]
                rep.improvements[r] = stats.probability_of_improvement(xs, ys, n_boot=n_boot)
    own = t.own
    if len(rows) < 2:
        rep.rank_note = "One variant only: there is nothing to rank against."
    elif len(tasks) < 2:
        rep.rank_note = f"{len(tasks)} task(s) that every variant has: a rank test needs at least 2."
    else:
        # (tasks, variants) of seed means, higher is better
        scores = np.stack([_oriented(t.mean[own, c], t.lower_is_better[c]) for c in tasks])
        rep.rank_test = stats.friedman_nemenyi(scores, rows)


def build_report(root: str | Path, out: str | Path, *, datasets: list[str] | None = None,
                 metrics: list[str] | None = None, ckpt: str | None = None, align: str | None = None,
                 baseline: str | None = None, with_published: bool | str | None = None, n_boot: int = stats.N_BOOTSTRAP,
                 title: str | None = None, drop_absent_metrics: bool | None = None) -> Report:
    """The report of ``root`` written into ``out``. Settings not given are the sweep's (as for
    kbr-aggregate). Metrics absent from every results file are an error when they were asked for
    (``metrics``), else left out with a note; ``drop_absent_metrics`` decides it explicitly."""
    root, out = Path(root), Path(out)
    if not root.is_dir():
        raise ReportError(f"sweep folder '{root}' does not exist")
    s = _settings(root, datasets=datasets, metrics=metrics, ckpt=ckpt, align=align, baseline=baseline,
                  with_published=with_published)
    status = job_status(root, s["ckpt"], s["align"], s["datasets"])
    if not status:
        raise ReportError(f"no runs under '{root}': expected <variant>/<seed>/results/<dataset>_{s['ckpt']}_"
                          f"{s['align']}.yaml (or job folders of a running sweep)")
    rep = Report(root, out, s, status)
    try:
        rep.table = aggregate(root, s["datasets"], s["metrics"], s["ckpt"], s["align"], s["baseline"],
                              with_published=s["with_published"],
                              drop_absent_metrics=(not s["explicit_metrics"] if drop_absent_metrics is None
                                                   else drop_absent_metrics))
    except FileNotFoundError:
        rep.notes.append(f"No results yet ({s['ckpt']} checkpoint, {s['align']} alignment): only the status can be shown.")
    except (KeyError, ValueError) as e:
        raise ReportError(str(e.args[0] if e.args else e)) from e
    if rep.table is not None:
        if not rep.table.columns:
            raise ReportError(f"none of the metrics {s['metrics']} is in the results under '{root}'")
        rep.seeds = collect.collect_seed_values(root, rep.own_rows, rep.table.columns, s["ckpt"], s["align"])
        compute_statistics(rep, n_boot)
    runs = discover_runs(root, s["ckpt"], s["align"])
    rows = rep.own_rows or sorted({r.row for r in runs})
    prov = collect.provenance(root)
    rep.command, rep.commit = collect.sweep_command(root), prov.get("commit")
    rep.config_keys, rep.config_values = collect.config_differences(runs, rows)
    for r in sorted(runs, key=lambda r: r.seed):
        if r.row in rows and (p := collect.run_panels(r)):
            rep.panels.setdefault(r.row, []).append((r.seed, p[-1]))
    write_outputs(rep, runs, rows, title or f"kbr sweep report: {root.name or root}")
    return rep


# --- outputs ------------------------------------------------------------------------------------
def _csv(rows: list[list]) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


def _f(x) -> str:
    return "" if x is None or not math.isfinite(float(x)) else f"{float(x):.6g}"


def write_outputs(rep: Report, runs, rows: list[str], title: str) -> None:
    data, figs = rep.out / "data", rep.out / "figures"
    data.mkdir(parents=True, exist_ok=True)
    figs.mkdir(parents=True, exist_ok=True)
    atomic_write_text(data / "status.csv", _csv([["variant", "seed", "state", "detail"]] +
                                                [[j["row"], j["seed"], j["state"], j["detail"]] for j in rep.status]))
    t = rep.table
    if t is not None:
        atomic_write_text(data / "rank_delta.csv", to_csv(t))
        names = [short_name(d, m) for d, m in t.columns]
        seed_rows = [["variant", "seed", "dataset", "metric", "value"]]
        cell_rows = [["variant", "dataset", "metric", "n_seeds", "mean", "ci_low", "ci_high"]]
        for r in rep.own_rows:
            for seed in rep.seeds.seeds(r):
                for c, (d, m) in enumerate(t.columns):
                    seed_rows.append([r, seed, d, m, _f(rep.seeds.values[r][seed][c])])
            for c, (d, m) in enumerate(t.columns):
                x = rep.seeds.cell(r, c)
                lo, hi = rep.ci[r, c]
                cell_rows.append([r, d, m, x.size, _f(x.mean() if x.size else math.nan), _f(lo), _f(hi)])
        atomic_write_text(data / "seeds.csv", _csv(seed_rows))
        atomic_write_text(data / "cells.csv", _csv(cell_rows))
        rows_t = rep.own_rows
        base = rows_t.index(t.baseline) if t.baseline in rows_t else None
        fig = figures.seed_spread(rows_t, names, t.lower_is_better,
                                  [[rep.seeds.cell(r, c) for c in range(len(names))] for r in rows_t],
                                  [[rep.ci[r, c] for c in range(len(names))] for r in rows_t], base)
        rep.figures["seed_spread"] = figures.save(fig, figs / "seed_spread")
        if rep.improvements:
            imp = rep.improvements
            atomic_write_text(data / "improvement.csv", _csv(
                [["variant", "reference", "p_improvement", "ci_low_seeds", "ci_high_seeds", "ci_low_seeds_tasks",
                  "ci_high_seeds_tasks", "n_tasks", "seeds", "reference_seeds", "decided"]]
                + [[v, t.baseline, _f(i.point), _f(i.low), _f(i.high), _f(i.low_tasks), _f(i.high_tasks), i.n_tasks,
                    i.seeds[0], i.seeds[1], i.decided] for v, i in imp.items()]))
            fig = figures.improvement(list(imp), [i.point for i in imp.values()],
                                      [(i.low, i.high) for i in imp.values()],
                                      [(i.low_tasks, i.high_tasks) for i in imp.values()], t.baseline)
            rep.figures["improvement"] = figures.save(fig, figs / "improvement")
        if rep.rank_test is not None:
            rt = rep.rank_test
            atomic_write_text(data / "ranks.csv", _csv(
                [["variant", "average_rank", "n_tasks", "friedman_statistic", "p_value", "critical_difference"]]
                + [[v, _f(rt.avg_rank[i]), rt.n_tasks, _f(rt.statistic), _f(rt.p_value), _f(rt.cd)]
                   for i, v in enumerate(rt.variants)]))
            fig = figures.critical_difference(rt.variants, rt.avg_rank, rt.cd, rt.cliques() if rt.rejects else
                                              [(0, len(rt.variants) - 1)],
                                              f"average rank over {rt.n_tasks} tasks ({'Friedman' if len(rt.variants) > 2 else 'Wilcoxon'} "
                                              f"p = {rt.p_value:.3g})")
            rep.figures["critical_difference"] = figures.save(fig, figs / "critical_difference")
    training_figures(rep, runs, rows, data, figs)
    html = page.render(rep, title)
    atomic_write_text(rep.out / "index.html", html)


def training_figures(rep: Report, runs, rows: list[str], data: Path, figs: Path) -> None:
    """Loss, learned K and ground-truth learning curves from the runs' CSV logs, seeds as a band."""
    logs: dict[str, list[dict]] = {}
    for r in runs:
        if r.row in rows:
            m = collect.read_metrics_csv(r.dir)
            if m:
                logs.setdefault(r.row, []).append(m)
    if not logs:
        rep.notes.append("No training logs found (the CSV logger writes <run>/csv/version_*/metrics.csv; "
                         "runs logged to W&B only are drawn on W&B).")
        return
    out_rows = [["figure", "key", "variant", "run", "step", "value"]]

    def panel(figure: str, key: str) -> tuple[str, dict]:
        per_row = {row: [m[key] for m in ms if key in m] for row, ms in logs.items()}
        for row, series in per_row.items():
            for j, (steps, vals) in enumerate(series):
                out_rows.extend([figure, key, row, j, int(s), _f(v)] for s, v in zip(steps, vals))
        return key, {k: v for k, v in per_row.items() if v}

    keys = sorted({k for ms in logs.values() for m in ms for k in m})
    groups = {
        "training": [k for k in ("train/loss", "train/loss/photo", "train/loss/smooth", "val/loss") if k in keys],
        "intrinsics": [k for k in ("K/fx", "K/fy", "K/cx", "K/cy") if k in keys],
        "ground_truth": [k for k in keys if k.startswith("zero_shot/") and
                         sum(len(m[k][0]) for ms in logs.values() for m in ms if k in m) > len(logs)],
    }
    if rep.table is not None:   # the curves of the table's metrics and alignment first
        wanted = {m for _, m in rep.table.columns}
        gt = [k for k in groups["ground_truth"] if k.split("/")[-1] in wanted and f"/{rep.settings['align']}/" in k]
        groups["ground_truth"] = gt or groups["ground_truth"][:6]
    for name, ks in groups.items():
        rep.curves_found[name] = len(ks)
        if not ks:
            continue
        panels = [panel(name, k) for k in ks]
        ref = None
        if name == "intrinsics":
            data_keys = {k: k.replace("K/", "K_data/") for k in ks}
            ref = {k: {row: float(np.mean([m[dk][1].mean() for m in ms if dk in m]))
                       for row, ms in logs.items() if any(dk in m for m in ms) and not any(k in m for m in ms)}
                   for k, dk in data_keys.items()}
        fig = figures.curves(panels, rows, ref)
        rep.figures[name] = figures.save(fig, figs / name)
    atomic_write_text(data / "curves.csv", _csv(out_rows))
