import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from kbr.sweep import aggregate
from kbr.cli.aggregate import main as aggregate_main

# shared/ lies beside the checkout (for developers and CI alike).
REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "kbr_results"

# The paper's leave-one-out table (shared/reference/README.md), all 60 numbers.
PAPER = {
    "base": [2.20, 0.00, 6.16, 57.60, 95.52, 14.39, 17.67, 82.23, 20.34, 17.08, 69.88],
    "fwd": [2.60, -0.08, 6.18, 57.47, 95.47, 14.36, 17.52, 82.22, 20.24, 17.20, 69.52],
    "no_rand_supp": [2.30, -0.60, 6.03, 58.23, 95.67, 14.17, 17.92, 82.43, 21.04, 16.04, 68.33],
    "no_learn_K": [4.00, -1.46, 6.30, 56.93, 95.38, 14.95, 17.11, 81.00, 20.46, 17.11, 69.56],
    "no_ar_aug": [4.50, -4.72, 7.42, 52.89, 93.99, 14.32, 17.87, 82.16, 21.32, 16.10, 67.64],
    "none": [5.40, -5.52, 7.47, 51.83, 94.19, 14.62, 17.01, 81.29, 21.21, 16.72, 67.03],
}
DATASETS = ["kitti_eigen_zhou", "mc", "syns_val"]
METRICS = ["AbsRel", "F-Score (10)", r"$\delta_{.25}$"]

needs_reference = pytest.mark.skipif(not REFERENCE.is_dir(), reason="shared/reference not beside the checkout")


@needs_reference
def test_reproduces_paper_leave_one_out_table():
    t = aggregate(REFERENCE, DATASETS, METRICS, baseline="base")
    assert set(t.variants) == set(PAPER) and t.variants[0] == "base"
    for i, v in enumerate(t.variants):
        got = [t.rank[i], t.delta[i], *t.mean[i]]
        assert np.allclose(np.round(got, 2), PAPER[v], atol=1e-9), (v, np.round(got, 2), PAPER[v])
    assert (t.n_seeds == 3).all()


@needs_reference
def test_cli_writes_csv_markdown_latex(tmp_path, capsys):
    args = [str(REFERENCE), "--csv", str(tmp_path / "t.csv"), "--markdown", str(tmp_path / "t.md"),
            "--latex", str(tmp_path / "t.tex")]
    assert aggregate_main(args) == 0
    out = capsys.readouterr().out
    assert "no_ar_aug" in out and "4.50" in out
    header = (tmp_path / "t.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["variant", "Rank", "Delta"] and header[3] == "kitti_eigen_zhou/AbsRel"
    assert "**2.20**" in (tmp_path / "t.md").read_text()
    assert r"\textbf{2.20}" in (tmp_path / "t.tex").read_text()


def _write(root, variant, seed, dataset, metrics):
    p = root / variant / seed / "results" / f"{dataset}_last_lsqr.yaml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(metrics))


def test_hand_computed_delta_and_rank(tmp_path):
    _write(tmp_path, "base", "000", "d", {"AbsRel": 10.0, "F-Score (10)": 50.0})
    _write(tmp_path, "base", "001", "d", {"AbsRel": 12.0, "F-Score (10)": 50.0})
    _write(tmp_path, "b", "000", "d", {"AbsRel": 11.0 * 0.9, "F-Score (10)": 55.0})
    t = aggregate(tmp_path, ["d"], ["AbsRel", "F-Score (10)"])
    assert t.mean[0].tolist() == [11.0, 50.0] and t.std[0, 0] == pytest.approx(1.0)
    # b: AbsRel 10% lower (better) and F 10% higher: Δ = +10; it is best everywhere.
    assert t.delta[1] == pytest.approx(10.0)
    assert t.rank.tolist() == [2.0, 1.0]


def test_ties_are_averaged(tmp_path):
    for v in ("base", "x"):
        _write(tmp_path, v, "000", "d", {"AbsRel": 5.0})
    t = aggregate(tmp_path, ["d"], ["AbsRel"])
    assert t.rank.tolist() == [1.5, 1.5]


def test_bad_inputs(tmp_path, caplog):
    with pytest.raises(FileNotFoundError, match="no results files"):
        aggregate(tmp_path, ["d"], ["AbsRel"])
    _write(tmp_path, "base", "000", "d", {"AbsRel": 5.0, "Foo": 1.0})
    _write(tmp_path, "base", "001", "d", {"RMSE": 5.0})
    # A metric no file has is a typo: an error naming what the files hold.
    with pytest.raises(KeyError, match=r"'Bar' is absent from every results file.*AbsRel"):
        aggregate(tmp_path, ["d"], ["Bar"])
    # A metric one seed lacks: that seed is left out of the cell and listed.
    t = aggregate(tmp_path, ["d"], ["AbsRel"])
    assert t.mean[0, 0] == 5.0 and t.n_seeds[0, 0] == 1
    assert any("base/001" in m and "'AbsRel' absent" in m for m in t.missing)
    with pytest.raises(KeyError, match="direction"):
        aggregate(tmp_path, ["d"], ["Foo"])
    shutil.rmtree(tmp_path / "base" / "001")
    assert aggregate(tmp_path, ["d"], ["Foo"], directions={"Foo": False}).mean[0, 0] == 1.0
    _write(tmp_path, "x", "000", "e", {"AbsRel": 5.0})
    _write(tmp_path, "base", "000", "e", {"AbsRel": 4.0})
    _write(tmp_path, "x", "000", "d", {"AbsRel": 5.0})
    _write(tmp_path, "x", "001", "e", {"AbsRel": 5.0})   # x/001 lacks dataset d: reported
    (tmp_path / "x" / "001" / "results" / "d_last_lsqr.yaml.tmp").write_text("AbsRel: 1")  # being written
    t = aggregate(tmp_path, ["d", "e"], ["AbsRel"])
    assert any("x/001" in m and "d_last_lsqr" in m for m in t.missing)
    assert t.n_seeds.tolist() == [[1, 1], [1, 2]]          # the .tmp file is never read
    assert "missing results" in caplog.text
    before = {p: p.read_bytes() for p in tmp_path.rglob("*.yaml")}
    aggregate_main([str(tmp_path), "--datasets", "d", "e", "--metrics", "AbsRel"])
    assert before == {p: p.read_bytes() for p in tmp_path.rglob("*.yaml")}   # inputs untouched


def test_published_rows_reproduce_the_paper_base_row():
    """The shipped copy of the published results (package data) gives the paper's rows."""
    from kbr.sweep import PUBLISHED_ROOT

    assert len(list(PUBLISHED_ROOT.glob("*/*/results/*_last_*.yaml"))) == 6 * 3 * 22
    if REFERENCE.is_dir():  # the shipped copy is the published data, byte for byte
        for f in REFERENCE.glob("*/*/results/*_last_*.yaml"):
            assert (PUBLISHED_ROOT / f.relative_to(REFERENCE)).read_bytes() == f.read_bytes()
    t = aggregate(PUBLISHED_ROOT, DATASETS, METRICS, with_published=True)
    i = t.variants.index("KBR paper: base")
    assert t.published[i] and not t.published[0]
    assert np.allclose(np.round([t.rank[i], t.delta[i], *t.mean[i]], 2), PAPER["base"], atol=1e-9)
    for v, row in PAPER.items():
        j = t.variants.index(f"KBR paper: {v}")
        assert np.allclose(np.round([t.rank[j], t.delta[j], *t.mean[j]], 2), row, atol=1e-9)
    # our rows are the same data: z = 0 everywhere; the published rows carry no z
    assert np.allclose(t.z[:6], 0) and np.isnan(t.z[6:]).all()


def test_with_published_marks_cells_outside_the_seed_spread(tmp_path, capsys):
    """Our base row: KEZ AbsRel 6.50 (published 6.16 ± 0.06 over 3 seeds) is flagged; the rest
    equals the published means. Rank/Δ of our rows are over our rows only."""
    from kbr.sweep import PUBLISHED_ROOT, read_results

    for seed in ("000", "001"):
        for d in DATASETS:
            pub = [read_results(PUBLISHED_ROOT / "base" / s / "results" / f"{d}_last_lsqr.yaml")
                   for s in ("042", "195", "335")]
            res = {m: float(np.mean([p[m] for p in pub])) for m in METRICS}
            if d == "kitti_eigen_zhou":
                res["AbsRel"] = 6.50
            _write(tmp_path, "base", seed, d, res)
    md_path = tmp_path / "t.md"
    assert aggregate_main([str(tmp_path), "--with-published", "--markdown", str(md_path), "--csv",
                           str(tmp_path / "t.csv")]) == 0
    t = aggregate(tmp_path, DATASETS, METRICS, with_published=True)
    assert t.variants == ["base", "KBR paper: base"]
    pub = [read_results(PUBLISHED_ROOT / "base" / s / "results" / "kitti_eigen_zhou_last_lsqr.yaml")["AbsRel"]
           for s in ("042", "195", "335")]
    assert t.z[0, 0] == pytest.approx((6.50 - np.mean(pub)) / np.std(pub, ddof=1))
    assert t.z[0, 0] > 2 and np.allclose(t.z[0, 1:], 0, atol=1e-6)
    assert t.rank[0] == 1.0 and t.delta[0] == 0.0            # alone among our rows
    md = md_path.read_text()
    row = next(line for line in md.splitlines() if line.startswith("| base |"))
    assert "6.50 ± 0.00 †" in row and row.count("†") == 1
    paper = next(line for line in md.splitlines() if line.startswith("| KBR paper: base |"))
    assert "(2.20)" in paper and "6.16 ± 0.06" in paper and "57.60 ± 0.07" in paper
    rows = {r[0]: r for r in csv.reader((tmp_path / "t.csv").open())}
    head = rows["variant"]
    assert rows["KBR paper: base"][head.index("source")] == "published"
    assert float(rows["base"][head.index("kitti_eigen_zhou/AbsRel z")]) > 2
