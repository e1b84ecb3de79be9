"""kbr-report: its statistics against hand-computed cases, the page of the published results, and what
bad input gets."""
import csv
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from kbr.cli.aggregate import main as aggregate_main
from kbr.cli.report import main as report_main
from kbr.report import stats
from kbr.sweep.table import PUBLISHED_ROOT

DELTA_25 = r"$\delta_{.25}$"


# --- statistics ----------------------------------------------------------------------------------
def test_pairwise_improvement_by_hand():
    # 3 > 1, 3 < 3.5, 4 > 1, 4 > 3.5: three pairs of four
    assert stats.pairwise_improvement([3, 4], [1, 3.5]) == 0.75
    assert stats.pairwise_improvement([2], [2]) == 0.5            # a tie counts half
    assert stats.pairwise_improvement([1, 2], [5, 6]) == 0.0


def test_probability_of_improvement_averages_tasks_and_reads_its_intervals():
    xs = [[3, 4], [1, 2]]         # task 1: 0.75; task 2: 0 (both below 5, 6)
    ys = [[1, 3.5], [5, 6]]
    imp = stats.probability_of_improvement(xs, ys, n_boot=500)
    assert imp.point == pytest.approx(0.375)
    assert imp.n_tasks == 2 and imp.seeds == (2, 2)
    assert 0 <= imp.low <= imp.point <= imp.high <= 1
    assert imp.low_tasks <= imp.low and imp.high_tasks >= imp.high   # resampling tasks too widens it
    assert not imp.decided
    # Complete separation on every task: every resample says 1
    sure = stats.probability_of_improvement([[5, 6, 7]] * 3, [[1, 2, 3]] * 3, n_boot=200)
    assert (sure.point, sure.low, sure.high, sure.low_tasks) == (1, 1, 1, 1) and sure.decided
    # One seed: a point, no interval
    one = stats.probability_of_improvement([[5]], [[1, 2]])
    assert one.point == 1 and math.isnan(one.low) and not one.decided


def test_degenerate_seed_interval_is_not_a_decision():
    # Better on 6 tasks and worse on 3, each completely: the seeds-only interval is [0.667, 0.667]
    xs = [[5, 6, 7]] * 6 + [[1, 2, 3]] * 3
    ys = [[1, 2, 3]] * 6 + [[5, 6, 7]] * 3
    imp = stats.probability_of_improvement(xs, ys, n_boot=2000)
    assert imp.point == pytest.approx(2 / 3) and imp.low == imp.high == pytest.approx(2 / 3)
    assert imp.low_tasks < 0.5 < imp.high_tasks and not imp.decided


def test_bootstrap_mean_ci():
    lo, hi = stats.bootstrap_mean_ci([1.0, 2.0, 3.0], n_boot=4000)
    assert 1.0 <= lo < 2.0 < hi <= 3.0
    assert stats.bootstrap_mean_ci([2.0, 2.0]) == (2.0, 2.0)
    assert all(math.isnan(v) for v in stats.bootstrap_mean_ci([2.0, float("nan")]))


def test_nemenyi_critical_values_match_demsar_table():
    # Demšar (2006), Table 5(a), alpha = 0.05
    for k, q in zip(range(2, 7), (1.960, 2.343, 2.569, 2.728, 2.850)):
        assert stats.nemenyi_critical_difference(k, 1) / math.sqrt(k * (k + 1) / 6) == pytest.approx(q, abs=1e-3)
    assert stats.nemenyi_critical_difference(6, 9) == pytest.approx(2.850 * math.sqrt(42 / 54), abs=1e-3)


def test_friedman_by_hand():
    # 4 tasks, 3 variants, A always best, C always worst: rank sums 4, 8, 12;
    # chi2 = 12 / (n k (k+1)) * sum R^2 - 3 n (k+1) = 12 / 48 * 224 - 48 = 8, p = exp(-8/2)
    scores = np.array([[3, 2, 1], [9, 5, 4], [0.3, 0.2, 0.1], [7, 6, 5]], float)
    rt = stats.friedman_nemenyi(scores, ["A", "B", "C"])
    assert rt.statistic == pytest.approx(8.0) and rt.p_value == pytest.approx(math.exp(-4))
    assert list(rt.avg_rank) == [1, 2, 3] and rt.rejects
    cd = 2.343 * math.sqrt(3 * 4 / 24)
    assert rt.cd == pytest.approx(cd, abs=1e-3)           # 1.657: A and C apart, B within one CD of both
    assert rt.separated("A", "C") and not rt.separated("A", "B")
    assert rt.cliques() == [(0, 1), (1, 2)]
    with pytest.raises(ValueError, match="NaN"):
        stats.friedman_nemenyi(np.array([[1, np.nan], [2, 3]]), ["A", "B"])


# --- the published results: the real example ---------------------------------------------------
@pytest.fixture(scope="module")
def published_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "published"
    assert report_main([str(PUBLISHED_ROOT), "--out", str(out)]) == 0
    return out


def _html_cells(html: str) -> dict[tuple[str, str], float]:
    cells = {}
    for row in re.findall(r"<tr data-variant='([^']+)'>(.*?)</tr>", html):
        for col, val in re.findall(r'data-col="([^"]+)" data-value="([^"]*)"', row[1]):
            if val:
                cells[row[0], col.replace("&#x27;", "'")] = float(val)
    return cells


def test_published_page_table_equals_kbr_aggregate(published_report, tmp_path):
    agg = tmp_path / "agg.csv"
    assert aggregate_main([str(PUBLISHED_ROOT), "--csv", str(agg)]) == 0
    rows = list(csv.DictReader(agg.open()))
    html = (published_report / "index.html").read_text()
    cells = _html_cells(html)
    cols = [c for c in rows[0] if "/" in c and not c.endswith((" std", " n", " z"))]
    assert len(cols) == 9 and len(rows) == 6
    for r in rows:
        for c in cols:
            assert cells[r["variant"], c] == pytest.approx(float(r[c]), abs=1e-6)
    # The paper's table: base Rank 2.20, none Δ -5.52
    assert "<td class=\"best\" data-col=\"Rank\">2.20</td>" in html and ">-5.52<" in html


def test_published_page_sections_and_files(published_report):
    html = (published_report / "index.html").read_text()
    for section in ("status", "table", "seeds", "significance", "training", "ground-truth", "reproduce"):
        assert f'<section id="{section}">' in html
    assert html.count("How to read this:") == 7
    assert "18 jobs: 18 completed." in html
    assert not re.search(r"(src|href)=['\"]https?:", html)           # nothing fetched at view time
    assert "<script" not in html                                      # reads without JavaScript
    for name in ("seed_spread", "improvement", "critical_difference"):
        assert f'data-figure="{name}"' in html
        svg = (published_report / "figures" / f"{name}.svg").read_text()
        assert svg.count("<path") > 10
        assert (published_report / "figures" / f"{name}.png").stat().st_size > 5000
    for name in ("status", "seeds", "cells", "improvement", "ranks", "rank_delta"):
        assert (published_report / "data" / f"{name}.csv").is_file()


def test_published_improvement_matches_its_definition(published_report):
    """P(fwd better than base) recomputed here from seeds.csv by the formula."""
    seeds = list(csv.DictReader((published_report / "data" / "seeds.csv").open()))
    val = {}
    for r in seeds:
        val.setdefault((r["variant"], r["dataset"], r["metric"]), []).append(float(r["value"]))
    imp = {r["variant"]: r for r in csv.DictReader((published_report / "data" / "improvement.csv").open())}
    for variant in ("fwd", "no_rand_supp", "no_learn_K", "no_ar_aug", "none"):
        ps = []
        for (v, d, m), x in val.items():
            if v != variant:
                continue
            y = val["base", d, m]
            sign = -1 if m == "AbsRel" else 1
            ps.append(np.mean([(sign * a > sign * b) + 0.5 * (a == b) for a in x for b in y]))
        assert len(ps) == 9
        assert float(imp[variant]["p_improvement"]) == pytest.approx(np.mean(ps), abs=1e-5)
    # What the published seeds say (the note reports these)
    assert imp["none"]["decided"] == "True" and imp["no_learn_K"]["decided"] == "True"
    assert imp["fwd"]["decided"] == "False" and imp["no_rand_supp"]["decided"] == "False"
    ranks = {r["variant"]: r for r in csv.DictReader((published_report / "data" / "ranks.csv").open())}
    assert float(ranks["base"]["p_value"]) < 0.05
    assert float(ranks["none"]["average_rank"]) - float(ranks["base"]["average_rank"]) > float(ranks["base"]["critical_difference"])


def test_published_spec_for_wandb(published_report):
    import json

    spec = json.loads((published_report / "wandb_report.json").read_text())
    assert spec["project"] == "kbr" and spec["group"]
    types = [p["type"] for b in spec["blocks"] if b["type"] == "PanelGrid" for p in b["panels"]]
    assert {"WeavePanelSummaryTable", "MediaBrowser", "LinePlot"} <= set(types)
    media = next(p for b in spec["blocks"] if b["type"] == "PanelGrid" for p in b["panels"] if p["type"] == "MediaBrowser")
    assert media["media_keys"] == ["report/figure/seed_spread", "report/figure/improvement",
                                   "report/figure/critical_difference"]
    wr = pytest.importorskip("wandb_workspaces.reports.v2")
    from kbr.report.wandb_report import report_from_spec

    report = report_from_spec(spec)   # built offline; .save() would publish it
    assert isinstance(report, wr.Report) and len(report.blocks) == len(spec["blocks"])
    assert isinstance(report.blocks[2].panels[2], wr.WeavePanelSummaryTable)


# --- bad input ---------------------------------------------------------------------------------
def _copy(variants: dict[str, list[str]], dst: Path) -> Path:
    for v, seeds in variants.items():
        for s in seeds:
            shutil.copytree(PUBLISHED_ROOT / v / s, dst / v / s)
    return dst


def _run(root: Path, out: Path, capsys, *extra) -> tuple[int, str, str]:
    code = report_main([str(root), "--out", str(out), "--n-boot", "200", *extra])
    o = capsys.readouterr()
    return code, o.out, o.err


def test_empty_and_absent_folders_get_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code, _, err = _run(tmp_path / "empty", tmp_path / "o1", capsys)
    assert code == 2 and err.strip().count("\n") == 0 and "no runs under" in err and "<variant>/<seed>" in err
    code, _, err = _run(tmp_path / "nope", tmp_path / "o2", capsys)
    assert code == 2 and "does not exist" in err
    code, _, err = _run(PUBLISHED_ROOT, tmp_path / "o3", capsys, "--metrics", "NoSuchMetric")
    assert code == 2 and "NoSuchMetric" in err and "\n" not in err.strip()
    assert not (tmp_path / "o1" / "index.html").exists()


def test_one_variant_and_one_seed_say_so(tmp_path, capsys):
    root = _copy({"base": ["042", "195"]}, tmp_path / "one_variant")
    code, _, _ = _run(root, tmp_path / "o1", capsys)
    html = (tmp_path / "o1" / "index.html").read_text()
    assert code == 0 and "One variant only: there is nothing to rank against." in html
    root = _copy({"base": ["042", "195", "335"], "fwd": ["042"]}, tmp_path / "one_seed")
    code, out, _ = _run(root, tmp_path / "o2", capsys)
    html = (tmp_path / "o2" / "index.html").read_text()
    assert code == 0 and "One seed only, no interval: fwd." in html and "no interval (one seed)" in html
    assert "fwd: P(better than base)" in out and "no interval" in out


def test_non_numeric_value_is_listed_not_plotted(tmp_path, capsys):
    root = _copy({"base": ["042", "195"], "fwd": ["042", "195"]}, tmp_path / "sweep")
    f = root / "fwd" / "195" / "results" / "kitti_eigen_zhou_last_lsqr.yaml"
    data = yaml.safe_load(f.read_text())
    data["AbsRel"] = "n/a"
    f.write_text(yaml.safe_dump(data, allow_unicode=True))
    code, _, _ = _run(root, tmp_path / "o", capsys)
    html = (tmp_path / "o" / "index.html").read_text()
    assert code == 0 and "fwd/195: &#x27;AbsRel&#x27; in kitti_eigen_zhou_last_lsqr.yaml is not a finite number" in html
    cells = list(csv.DictReader((tmp_path / "o" / "data" / "cells.csv").open()))
    kez = next(c for c in cells if c["variant"] == "fwd" and c["dataset"] == "kitti_eigen_zhou" and c["metric"] == "AbsRel")
    assert kez["n_seeds"] == "1"


def test_different_datasets_per_seed(tmp_path, capsys):
    root = _copy({"base": ["042", "195"], "fwd": ["042", "195"]}, tmp_path / "sweep")
    (root / "fwd" / "042" / "results" / "mc_last_lsqr.yaml").unlink()
    for f in (root / "fwd" / "195" / "results").glob("mc_*"):
        f.unlink()
    code, _, _ = _run(root, tmp_path / "o", capsys)
    html = (tmp_path / "o" / "index.html").read_text()
    assert code == 0 and "shown but not ranked (no value for fwd)" in html
    assert "incomplete" in html and "missing mc_last_lsqr.yaml" in html
    imp = next(csv.DictReader((tmp_path / "o" / "data" / "improvement.csv").open()))
    assert imp["n_tasks"] == "6"        # the MC columns are left out of the comparison


def test_running_and_failed_jobs_are_shown(tmp_path, capsys):
    root = _copy({"base": ["042", "195"], "fwd": ["042"]}, tmp_path / "sweep")
    (root / "fwd" / "195").mkdir(parents=True)
    (root / "fwd" / "195" / "job_status.yaml").write_text("status: FAILED\nerror: 'RuntimeError: CUDA out of memory'\n")
    (root / "none" / "042").mkdir(parents=True)
    (root / "none" / "042" / "job_status.yaml").write_text("status: RUNNING\nhost: node7\nstarted: '2026-12-22T01:00:00'\n")
    code, _, _ = _run(root, tmp_path / "o", capsys)
    html = (tmp_path / "o" / "index.html").read_text()
    assert code == 0 and "5 jobs: 3 completed, 1 failed, 1 running." in html
    assert "RuntimeError: CUDA out of memory" in html and "node7" in html


def test_prediction_panel_columns_and_invalid_ground_truth():
    from kbr.viz import prediction_panel

    img = np.full((8, 12, 3), 100, np.uint8)
    disp = np.tile(np.linspace(0.1, 1, 6, dtype=np.float32), (4, 1))      # half size: resized to 8 x 12
    depth = np.full((8, 12), 10.0, np.float32)
    depth[:, :3] = 0                                                       # no ground truth there
    panel = prediction_panel([(img, disp, depth), (img, disp, None)][:1])
    assert panel.shape == (8, 36, 3)
    assert (panel[:, :12] == 100).all()
    assert (panel[:, 24:27] == 0).all() and panel[:, 27:].max() > 0       # invalid -> black
    left, right = panel[:, 12].astype(int).sum(), panel[:, 23].astype(int).sum()
    assert right > left                                                    # magma: near (high disparity) is brighter
    two = prediction_panel([(img, disp, depth), (img, disp, depth)])
    assert two.shape == (16, 36, 3)


def test_figures_and_significance_go_to_the_summary_run_offline(tmp_path, monkeypatch):
    """The sweep's W&B summary run gets the report's images and tables (offline: the run's files)."""
    from kbr.report.build import build_report
    from kbr.report.wandb_report import log_report_to_summary_run
    from kbr.tracking import SUMMARY_RUN_ID_FILE

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    root = _copy({"base": ["042", "195"], "fwd": ["042", "195"], "none": ["042", "195"]}, tmp_path / "sweep")
    rep = build_report(root, root / "report", n_boot=200)
    run_id = log_report_to_summary_run(rep)
    assert run_id and (root / SUMMARY_RUN_ID_FILE).read_text().strip() == run_id
    run_dir = next((root / "wandb").glob(f"offline-run-*-{run_id}"))
    images = sorted(p.name for p in (run_dir / "files" / "media" / "images" / "report" / "figure").glob("*.png"))
    assert [n.split("_")[0] for n in images] == ["critical", "improvement", "seed"], images
    tables = {p.name.split("_")[0] for p in (run_dir / "files" / "media" / "table" / "report" / "table").glob("*.json")}
    assert tables == {"improvement", "ranks"}
