"""The report as a person sees it: a small real sweep (2 variants x 2 seeds on the embedded data, CSV
logs) builds its own page at the end, and both that page and the published-results page are opened in
a real headless browser (Debian's chromium through Playwright): no console error, no request leaves
the file, the table equals ``kbr-aggregate --csv``, every figure is there and not blank."""
import csv
import io
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_overrides

from kbr.cli.aggregate import main as aggregate_main
from kbr.cli.report import main as report_main
from kbr.sweep.table import PUBLISHED_ROOT

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(os.environ.get("KBR_TEST_ARTIFACTS", ROOT / ".test-artifacts"))


@pytest.fixture(scope="module")
def browser():
    """Chromium through Playwright; skipped with the reason when either is not installed (.ci/run
    installs both)."""
    if CHROMIUM is None:
        pytest.skip("no chromium on this machine (Debian: apt-get install chromium; .ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e .[dev])")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


def inspect_page(browser, index: Path, shot: Path) -> dict:
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    console, requests = [], []
    page.on("console", lambda m: console.append(f"{m.type}: {m.text}") if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
    page.on("request", lambda r: requests.append(r.url))
    page.goto(index.as_uri())
    page.wait_for_load_state("load")
    figures = {}
    for el in page.query_selector_all("figure[data-figure]"):
        box = el.query_selector("svg").bounding_box()
        png = el.screenshot()
        figures[el.get_attribute("data-figure")] = (box, pixel_spread(png))
    cells = page.eval_on_selector_all(
        "table[data-table=rank_delta] tr[data-variant] td[data-value]",
        "tds => tds.map(td => [td.parentElement.dataset.variant, td.dataset.col, td.dataset.value])")
    images = page.eval_on_selector_all("img", "imgs => imgs.map(i => [i.naturalWidth, i.complete])")
    shot.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shot), full_page=True)
    page.close()
    return {"console": console, "requests": requests, "figures": figures, "cells": cells, "images": images}


def pixel_spread(png: bytes) -> float:
    from PIL import Image

    return float(np.asarray(Image.open(io.BytesIO(png)).convert("L"), float).std())


def check_page(seen: dict, index: Path, aggregate_csv: Path, figures: set[str]) -> None:
    assert seen["console"] == []
    assert seen["requests"] == [index.as_uri()]                       # nothing but the file itself
    assert figures <= set(seen["figures"]), sorted(seen["figures"])
    for name, (box, spread) in seen["figures"].items():
        assert box["width"] > 200 and box["height"] > 100, name
        assert spread > 10, f"figure {name} looks blank (pixel std {spread:.1f})"
    assert all(w > 0 and ok for w, ok in seen["images"])
    rows = list(csv.DictReader(aggregate_csv.open()))
    expected = {(r["variant"], c): float(r[c]) for r in rows if r["source"] == "ours"
                for c in r if "/" in c and not c.endswith((" std", " n", " z")) and r[c]}
    got = {(v, c): float(x) for v, c, x in seen["cells"]}
    assert set(got) == set(expected)
    for k, x in expected.items():
        assert got[k] == pytest.approx(x, abs=1e-6), k


def test_published_page_in_a_browser(browser, tmp_path):
    out = tmp_path / "published"
    assert report_main([str(PUBLISHED_ROOT), "--out", str(out)]) == 0
    assert aggregate_main([str(PUBLISHED_ROOT), "--csv", str(tmp_path / "agg.csv")]) == 0
    seen = inspect_page(browser, out / "index.html", ARTIFACTS / "report_published.png")
    check_page(seen, out / "index.html", tmp_path / "agg.csv", {"seed_spread", "improvement", "critical_difference"})


@pytest.mark.xdist_group("slurm")
def test_small_sweep_builds_its_page(browser, tiny_synthetic, tmp_path):
    """2 variants x 2 seeds, 2 epochs each, CSV logs: the multirun's end writes SWEEP/report/."""
    sweep = tmp_path / "sweep"
    over = [o for o in tiny_overrides(tiny_synthetic, tmp_path / "unused") if not o.startswith("hydra.run.dir")]
    cmd = [sys.executable, str(ROOT / "train.py"), "-m", "+experiment=kbr,ablate_learn_K", "seed=0,1", *over,
           "trainer.max_epochs=2", "+trainer.limit_train_batches=3", "trainer.limit_val_batches=1",
           "trainer.log_every_n_steps=1", f"hydra.sweep.dir={sweep}"]
    env = dict(os.environ, WANDB_MODE="disabled", PYTHONPATH=str(ROOT))
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    index = sweep / "report" / "index.html"
    assert index.is_file(), r.stderr[-3000:]
    html = index.read_text()
    assert "4 jobs: 4 completed." in html
    assert "python " in html and "+experiment=kbr,ablate_learn_K" in html      # Reproduce: the command
    assert re.search(r"Commit: <code>[0-9a-f]{40}", html)
    assert "<td>method.learn_K</td><td>True</td><td>False</td>" in html        # the one key that differs
    # Training: loss curves and the learned K against the fixed one, from the CSV logs
    curves = list(csv.DictReader((sweep / "report" / "data" / "curves.csv").open()))
    keys = {(c["key"], c["variant"]) for c in curves}
    assert ("train/loss", "base") in keys and ("train/loss", "no_learn_K") in keys
    assert ("K/fx", "base") in keys and ("K/fx", "no_learn_K") not in keys
    assert html.count("data:image/png;base64,") == 4 and html.count("(test_frames.png)") == 4   # the same test frames
    assert aggregate_main([str(sweep), "--csv", str(tmp_path / "agg.csv")]) == 0
    seen = inspect_page(browser, index, ARTIFACTS / "report_small_sweep.png")
    check_page(seen, index, tmp_path / "agg.csv", {"seed_spread", "improvement", "training", "intrinsics"})
    # Rebuilt by hand with the same result
    assert report_main([str(sweep), "--out", str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "data" / "cells.csv").read_text() == (sweep / "report" / "data" / "cells.csv").read_text()
