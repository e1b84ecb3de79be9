"""The report as one self-contained HTML page: inline styles, figures as inline SVG, panels as PNG data
URIs, no script and no external request, so it opens the same from a file share or an air-gapped
cluster and reads without JavaScript."""
from __future__ import annotations

import base64
import datetime as _dt
import html
import math

import numpy as np

from kbr.sweep.table import OUTLIER_Z, short_name

CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1180px;padding:0 18px 40px;color:#222}
h1{font-size:22px;margin:18px 0 4px}h2{font-size:18px;margin:28px 0 4px;border-bottom:1px solid #ddd;padding-bottom:3px}
.how{color:#555;font-style:italic;margin:2px 0 10px}.note{background:#fff8e1;border-left:3px solid #f0b400;padding:6px 10px;margin:8px 0}
table{border-collapse:collapse;margin:6px 0;font-size:13px}th,td{border:1px solid #ddd;padding:3px 7px;text-align:right;white-space:nowrap}
th{background:#f5f5f5}td:first-child,th:first-child{text-align:left}tr.pub td{color:#666;background:#fafafa}
.best{font-weight:700}.out{background:#fde8e8}.completed{color:#1b7f1b}.failed{color:#b00020}.running{color:#0a58ca}
.missing,.incomplete,.not-started{color:#a15c00}figure{margin:8px 0}figure svg{max-width:100%;height:auto}
.panels figure{display:inline-block;vertical-align:top;margin:4px 10px 4px 0}.panels img{image-rendering:pixelated;max-width:100%;border:1px solid #ddd}code,pre{font:12px ui-monospace,monospace;background:#f5f5f5}
pre{padding:8px;overflow-x:auto}nav a{margin-right:12px}
"""

SECTIONS = [("status", "Status"), ("table", "The table"), ("seeds", "Every seed"),
            ("significance", "What is significant"), ("training", "Training"),
            ("ground-truth", "Learning curves with ground truth"), ("reproduce", "Reproduce")]


def esc(x) -> str:
    return html.escape(str(x))


def _num(x: float, fmt: str = ".2f") -> str:
    return "—" if x is None or not np.isfinite(x) else format(float(x), fmt)


def _section(key: str, title: str, how: str, body: str) -> str:
    return f'<section id="{key}"><h2>{esc(title)}</h2><p class="how">How to read this: {esc(how)}</p>{body}</section>'


def _figure(rep, name: str, alt: str) -> str:
    svg = rep.figures.get(name)
    if not svg:
        return ""
    return (f'<figure role="img" aria-label="{esc(alt)}" data-figure="{esc(name)}">{svg}'
            f'<figcaption>{esc(alt)} (files: figures/{esc(name)}.svg, .png)</figcaption></figure>')


def status_section(rep) -> str:
    counts: dict[str, int] = {}
    for j in rep.status:
        counts[j["state"]] = counts.get(j["state"], 0) + 1
    summary = ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
    variants = list(dict.fromkeys(j["row"] for j in rep.status))
    seeds = sorted({j["seed"] for j in rep.status})
    cell = {(j["row"], j["seed"]): j for j in rep.status}
    grid = "<table data-table='status'><tr><th>variant</th>" + "".join(f"<th>{esc(s)}</th>" for s in seeds) + "</tr>"
    for v in variants:
        grid += f"<tr><td>{esc(v)}</td>"
        for s in seeds:
            j = cell.get((v, s))
            grid += ("<td>·</td>" if j is None else
                     f'<td class="{esc(j["state"].replace(" ", "-"))}" title="{esc(j["detail"])}">{esc(j["state"])}</td>')
        grid += "</tr>"
    grid += "</table>"
    details = [j for j in rep.status if j["state"] != "completed"]
    body = f"<p>{len(rep.status)} jobs: {esc(summary)}.</p>{grid}"
    if details:
        body += "<table><tr><th>job</th><th>state</th><th>detail</th></tr>" + "".join(
            f'<tr><td>{esc(j["row"])}/{esc(j["seed"])}</td><td class="{esc(j["state"].replace(" ", "-"))}">'
            f'{esc(j["state"])}</td><td style="text-align:left;white-space:normal">{esc(j["detail"])}</td></tr>'
            for j in details) + "</table>"
    return _section("status", "Status", "every job of the sweep as kbr-aggregate sees it; rebuild the page while the "
                    "sweep runs to follow it (data/status.csv).", body)


def table_section(rep) -> str:
    t = rep.table
    best = t.best()
    head = ["variant", "seeds", "Rank", "Δ (%)"] + [short_name(d, m) + (" ↓" if lo else " ↑")
                                                   for (d, m), lo in zip(t.columns, t.lower_is_better)]
    out = ["<div style='overflow-x:auto'><table data-table='rank_delta'><tr>" + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr>"]
    for i, v in enumerate(t.variants):
        n = [int(x) for x in t.n_seeds[i] if x]
        seeds = "0" if not n else (str(n[0]) if min(n) == max(n) else f"{min(n)}–{max(n)}")
        rk, dl = _num(t.rank[i]), _num(t.delta[i])
        if t.published[i]:
            rk, dl = f"({rk})", f"({dl})"
        cls = ' class="pub"' if t.published[i] else ""
        cells = [f"<td>{esc(v)}</td>", f"<td>{seeds}</td>",
                 f'<td class="{"best" if best.get(-1) == i else ""}" data-col="Rank">{rk}</td>',
                 f'<td class="{"best" if best.get(-2) == i else ""}" data-col="Delta">{dl}</td>']
        for c, (d, m) in enumerate(t.columns):
            x = t.mean[i, c]
            txt = _num(x)
            if np.isfinite(x) and t.n_seeds[i, c] > 1:
                txt += f" ± {t.std[i, c]:.2f}"
            outl = t.z is not None and np.isfinite(t.z[i, c]) and abs(t.z[i, c]) > OUTLIER_Z
            klass = " ".join(k for k, on in (("best", best.get(c) == i), ("out", outl)) if on)
            val = "" if not np.isfinite(x) else f"{x:.6f}"
            cells.append(f'<td class="{klass}" data-col="{esc(d)}/{esc(m)}" data-value="{val}">{txt}'
                         f'{" †" if outl else ""}</td>')
        out.append(f"<tr{cls} data-variant='{esc(v)}'>" + "".join(cells) + "</tr>")
    out.append("</table></div>")
    foot = [f"Δ relative to <code>{esc(t.baseline)}</code>; mean ± std over seeds (population std); bold = best."]
    if t.z is not None:
        foot.append(f"† (shaded): outside the published mean ± {OUTLIER_Z:g} s of the same variant.")
    foot += [esc(n) for n in t.notes]
    body = "".join(out) + "".join(f"<p>{f}</p>" for f in foot)
    if t.missing:
        body += "<details><summary>Missing ({})</summary><ul>{}</ul></details>".format(
            len(t.missing), "".join(f"<li>{esc(m)}</li>" for m in t.missing))
    return _section("table", "The table", "the paper's Rank/Δ: seeds averaged first; Rank is the mean rank over the "
                    "metric columns and Δ (lower is better); identical to kbr-aggregate --csv (data/rank_delta.csv).", body)


def seeds_section(rep) -> str:
    t = rep.table
    n = sorted({len(rep.seeds.seeds(r)) for r in rep.own_rows})
    notes = []
    if max(n, default=0) < 2:
        notes.append("Every variant has one seed: no interval can be drawn; the dots are single runs.")
    elif min(n) < 2:
        one = [r for r in rep.own_rows if len(rep.seeds.seeds(r)) < 2]
        notes.append(f"One seed only, no interval: {', '.join(one)}.")
    k = min((x for x in n if x >= 2), default=0)
    if k:
        notes.append("Intervals: 95 % percentile bootstrap of the mean over seeds only (the results files hold "
                     f"per-dataset means, not per-image values). With {k} seeds there are {math.comb(2 * k - 1, k)} "
                     "distinct resamples: the interval is coarse and too narrow, not a guarantee.")
    notes += [esc(p) for p in rep.seeds.problems]
    body = "".join(f'<p class="note">{x}</p>' for x in notes) + _figure(
        rep, "seed_spread", "each variant's seeds (dots), mean (bar) and 95 % interval (line); shaded: the "
        f"baseline's interval ({t.baseline})")
    return _section("seeds", "Every seed", "is a difference larger than the spread between seeds? If a variant's "
                    "dots sit inside the shaded baseline band, the seeds cannot tell it from the baseline "
                    "(data/seeds.csv, data/cells.csv).", body)


def significance_section(rep) -> str:
    t = rep.table
    parts = []
    if rep.improvements:
        rows = []
        for v, i in rep.improvements.items():
            rows.append(f"<tr data-variant='{esc(v)}'><td>{esc(v)}</td><td>{_num(i.point, '.3f')}</td>"
                        f"<td>[{_num(i.low, '.3f')}, {_num(i.high, '.3f')}]</td>"
                        f"<td>[{_num(i.low_tasks, '.3f')}, {_num(i.high_tasks, '.3f')}]</td>"
                        f"<td>{i.n_tasks}</td><td>{i.seeds[0]} / {i.seeds[1]}</td>"
                        f"<td style='text-align:left'>{i.verdict}</td></tr>")
        parts.append("<table data-table='improvement'><tr><th>variant</th><th>P(better than "
                     f"{esc(t.baseline)})</th><th>95 % interval, seeds</th><th>95 % interval, seeds and tasks</th><th>tasks</th><th>seeds (variant / base)</th>"
                     "<th>verdict</th></tr>" + "".join(rows) + "</table>")
        parts.append(_figure(rep, "improvement", "probability of improvement over the baseline (thick: seeds "
                             "interval; thin: seeds and tasks); 0.5 = no difference"))
        if not any(i.decided for i in rep.improvements.values()):
            parts.append('<p class="note">No ablation can be told apart from the baseline with these seeds: every '
                         "interval contains 0.5.</p>")
    elif t.baseline not in rep.own_rows:
        parts.append(f'<p class="note">No baseline ({esc(rep.settings["baseline"])}) among the variants: no '
                     "probability of improvement.</p>")
    rt = rep.rank_test
    if rt is not None:
        test = "Friedman" if len(rt.variants) >= 3 else "Wilcoxon signed-rank (two variants)"
        sep = [v for v in rt.variants if v != t.baseline and t.baseline in rt.variants and rt.separated(v, t.baseline)]
        verdict = (f"{test} rejects equal ranks (p = {rt.p_value:.3g} &lt; {rt.alpha}); Nemenyi's critical difference "
                   f"is {rt.cd:.2f} ranks; separated from <code>{esc(t.baseline)}</code>: "
                   f"{', '.join(f'<code>{esc(v)}</code>' for v in sep) or 'no variant'}."
                   if rt.rejects else
                   f"{test} does not reject equal ranks (p = {rt.p_value:.3g} ≥ {rt.alpha}): over these "
                   f"{rt.n_tasks} tasks the variants cannot be told apart by rank.")
        parts.append(f"<p>{verdict}</p>" + _figure(rep, "critical_difference", "critical-difference diagram: "
                     "average rank per variant (1 = best); a bar joins variants the post-hoc test cannot separate"))
        parts.append("<p>The tasks (dataset × metric columns) are not independent: three metrics of one dataset "
                     "move together, so the rank test is optimistic.</p>")
    elif rep.rank_note:
        parts.append(f'<p class="note">{esc(rep.rank_note)}</p>')
    return _section("significance", "What is significant", "P(better) is the chance that a random seed of the "
                    "variant beats a random seed of the baseline on a random task (rliable's probability of "
                    "improvement). Its first interval resamples the seeds within each task (rliable's stratified "
                    "bootstrap); the second resamples the tasks too, i.e. asks whether the effect would hold on other "
                    "tasks. A variant is told apart only when both exclude 0.5 (data/improvement.csv, data/ranks.csv).", "".join(parts))


def training_section(rep) -> str:
    body = _figure(rep, "training", "losses per variant: mean over seeds, band = min–max over seeds")
    body += _figure(rep, "intrinsics", "learned intrinsics (normalised by the image size); dashed: the dataset's "
                    "fixed K of variants that do not learn it")
    if not rep.curves_found.get("intrinsics") and rep.curves_found:
        body += "<p>No learned intrinsics in the logs.</p>"
    if rep.panels:
        cells = []
        for row, items in rep.panels.items():
            imgs = "".join(f'<figure><img alt="{esc(row)} seed {esc(s)}" src="data:image/png;base64,'
                           f'{base64.b64encode(p.read_bytes()).decode()}"><figcaption>{esc(row)} / {esc(s)} '
                           f'({esc(p.name)})</figcaption></figure>' for s, p in items)
            cells.append(f"<h3>{esc(row)}</h3>{imgs}")
        body += '<div class="panels">' + "".join(cells) + "</div>"
    body += "".join(f'<p class="note">{esc(n)}</p>' for n in rep.notes if "training logs" in n)
    return _section("training", "Training", "curves from the runs' own CSV logs, one colour per variant; depth "
                    "panels: image | disparity | automask, on the run's test frames where it wrote them "
                    "(data/curves.csv).", body or "<p>Nothing logged.</p>")


def ground_truth_section(rep) -> str:
    fig = _figure(rep, "ground_truth", "depth metrics on a fixed evaluation subset during training "
                  "(zero_shot/<dataset>/<align>/<metric>), seeds as a band")
    if not fig:
        fig = ("<p>No periodic evaluation in the logs: runs log <code>zero_shot/&lt;dataset&gt;/&lt;align&gt;/"
               "&lt;metric&gt;</code> every <code>data.eval.every_n_epochs</code> epochs when it is on (the demo: every epoch; preset=paper: off).</p>")
    return _section("ground-truth", "Learning curves with ground truth", "the table's metrics measured during "
                    "training on a fixed subset of the evaluation data: does a variant converge, and when?", fig)


def reproduce_section(rep) -> str:
    body = [f"<p>Command: <code>{esc(rep.command)}</code></p>" if rep.command else
            "<p>Command: not recorded (no multirun.yaml in the folder).</p>",
            f"<p>Commit: <code>{esc(rep.commit)}</code></p>" if rep.commit else
            "<p>Commit: not recorded (sweeps started by kbr record it in .provenance.yaml).</p>"]
    if rep.config_keys:
        rows = list(rep.config_values)
        head = "<tr><th>key</th>" + "".join(f"<th>{esc(r)}</th>" for r in rows) + "</tr>"
        body.append("<table data-table='config'>" + head + "".join(
            f"<tr><td>{esc(k)}</td>" + "".join(f"<td>{esc(rep.config_values[r][k])}</td>" for r in rows) + "</tr>"
            for k in rep.config_keys) + "</table>")
    else:
        body.append("<p>No resolved configs to compare (.hydra/config.yaml), or no key differs.</p>")
    return _section("reproduce", "Reproduce", "the command, the code version and the only config keys that differ "
                    "between variants.", "".join(body))


def render(rep, title: str) -> str:
    stamp = _dt.datetime.now().isoformat(timespec="seconds")
    parts = [status_section(rep)]
    if rep.table is not None:
        parts += [table_section(rep), seeds_section(rep), significance_section(rep)]
    else:
        parts += [f'<p class="note">{esc(n)}</p>' for n in rep.notes if "No results" in n]
    parts += [training_section(rep), ground_truth_section(rep), reproduce_section(rep)]
    nav = "".join(f'<a href="#{k}">{esc(v)}</a>' for k, v in SECTIONS)
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><meta name='viewport' "
            f"content='width=device-width, initial-scale=1'><title>{esc(title)}</title><style>{CSS}</style></head>"
            f"<body><h1>{esc(title)}</h1><p>{esc(rep.root)} · built {stamp} by kbr-report · "
            f"{esc(rep.settings['ckpt'])} checkpoint, {esc(rep.settings['align'])} alignment</p><nav>{nav}</nav>"
            + "".join(parts) + "</body></html>\n")
