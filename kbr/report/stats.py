"""What an ablation's seeds can and cannot tell: bootstrap intervals, probability of improvement, and
a rank test over tasks with its critical difference.

A *task* is one (dataset, metric) column of the Rank/Δ table; every value here is oriented so that
higher is better (lower-is-better metrics are negated) before it is compared.

- :func:`bootstrap_mean_ci`: percentile interval of a cell's seed mean, resampling its seeds. With
  3 seeds there are only 10 distinct resamples, so the interval is coarse and tends to be too narrow;
  the page says so.
- :func:`probability_of_improvement`: the rliable statistic (Agarwal et al., NeurIPS 2021): for each
  task the Mann-Whitney probability that a random seed of X beats a random seed of Y (ties count
  half), averaged over tasks; its interval comes from a stratified bootstrap that resamples the
  seeds of X and of Y independently within every task.
- :func:`friedman_nemenyi`: Friedman's test over tasks (blocks) and variants (treatments) on the seed
  means, then Nemenyi's critical difference of average ranks (Demšar, JMLR 2006), the quantity a
  critical-difference diagram draws; scipy gives the test and the studentized range.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

CONFIDENCE = 0.95
N_BOOTSTRAP = 2000


def _rng(seed: int | None) -> np.random.Generator:
    return np.random.default_rng(0 if seed is None else seed)


def bootstrap_mean_ci(values, confidence: float = CONFIDENCE, n_boot: int = N_BOOTSTRAP,
                      seed: int | None = 0) -> tuple[float, float]:
    """(low, high) percentile interval of the mean of ``values`` (the seeds of one cell); NaNs are
    dropped; (nan, nan) with fewer than two values, where there is no spread to resample."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return math.nan, math.nan
    idx = _rng(seed).integers(0, x.size, size=(n_boot, x.size))
    means = x[idx].mean(1)
    a = (1 - confidence) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def pairwise_improvement(x, y) -> float:
    """P(X > Y) for one task: the share of (seed of X, seed of Y) pairs where X is better, ties
    counting half (higher is better)."""
    x, y = np.asarray(x, float)[:, None], np.asarray(y, float)[None, :]
    return float(((x > y) + 0.5 * (x == y)).mean())


@dataclass
class Improvement:
    """P(variant better than the reference) over seeds x tasks, with its bootstrap interval."""
    point: float
    low: float                      # interval resampling the seeds within each task (rliable's)
    high: float
    n_tasks: int
    seeds: tuple[int, int]          # seeds of the variant and of the reference (fewest over tasks)
    low_tasks: float = math.nan     # interval resampling the tasks as well as the seeds
    high_tasks: float = math.nan

    @property
    def decided(self) -> bool:
        """Both intervals exclude 0.5 on the same side. The seeds-only interval alone is degenerate
        when every task separates the seeds completely (with 3 seeds, often): a variant better on 6
        of 9 tasks and worse on 3 gets 0.667 in every resample, which says nothing about the next task."""
        ivs = [(lo, hi) for lo, hi in ((self.low, self.high), (self.low_tasks, self.high_tasks))
               if math.isfinite(lo) and math.isfinite(hi)]
        return bool(ivs) and (all(lo > 0.5 for lo, _ in ivs) or all(hi < 0.5 for _, hi in ivs))

    @property
    def verdict(self) -> str:
        if self.decided:
            return "better" if self.low > 0.5 else "worse"
        return "cannot be told apart" if math.isfinite(self.low) else "no interval (one seed)"


def probability_of_improvement(xs: list, ys: list, confidence: float = CONFIDENCE, n_boot: int = N_BOOTSTRAP,
                               seed: int | None = 0) -> Improvement:
    """``xs[t]`` and ``ys[t]``: the seeds' values of X and of Y on task t (higher is better, any
    number of seeds per task, NaNs dropped). Tasks where either side has no value are left out."""
    pairs = []
    for x, y in zip(xs, ys):
        x, y = np.asarray(x, float), np.asarray(y, float)
        x, y = x[np.isfinite(x)], y[np.isfinite(y)]
        if x.size and y.size:
            pairs.append((x, y))
    if not pairs:
        return Improvement(math.nan, math.nan, math.nan, 0, (0, 0))
    point = float(np.mean([pairwise_improvement(x, y) for x, y in pairs]))
    seeds = (min(x.size for x, _ in pairs), min(y.size for _, y in pairs))
    if min(seeds) < 2:
        return Improvement(point, math.nan, math.nan, len(pairs), seeds)
    rng = _rng(seed)
    per_task = np.zeros((len(pairs), n_boot))
    for t, (x, y) in enumerate(pairs):   # stratified: each task's seeds resampled on their own
        xb = x[rng.integers(0, x.size, size=(n_boot, x.size))]
        yb = y[rng.integers(0, y.size, size=(n_boot, y.size))]
        gt = (xb[:, :, None] > yb[:, None, :]) + 0.5 * (xb[:, :, None] == yb[:, None, :])
        per_task[t] = gt.mean((1, 2))
    a = (1 - confidence) / 2
    boot = per_task.mean(0)
    tasks = rng.integers(0, len(pairs), size=(n_boot, len(pairs)))
    boot_tasks = per_task[tasks, np.arange(n_boot)[:, None]].mean(1)
    return Improvement(point, float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a)), len(pairs), seeds,
                       float(np.quantile(boot_tasks, a)), float(np.quantile(boot_tasks, 1 - a)))


def nemenyi_critical_difference(k: int, n: int, alpha: float = 0.05) -> float:
    """Two average ranks of ``k`` treatments over ``n`` blocks differ at level ``alpha`` when they are
    more than ``q_alpha * sqrt(k (k + 1) / (6 n))`` apart; ``q_alpha`` is the studentized range's
    upper quantile over sqrt(2) (Demšar's table: k = 2..6 -> 1.960, 2.343, 2.569, 2.728, 2.850)."""
    if k < 2 or n < 1:
        return math.nan
    q = sps.studentized_range.ppf(1 - alpha, k, np.inf) / math.sqrt(2)
    return float(q * math.sqrt(k * (k + 1) / (6 * n)))


@dataclass
class RankTest:
    variants: list[str]
    avg_rank: np.ndarray            # (k,), 1 = best
    n_tasks: int
    statistic: float                # Friedman's chi-square
    p_value: float
    cd: float                       # Nemenyi critical difference at alpha
    alpha: float = 0.05

    @property
    def rejects(self) -> bool:
        return math.isfinite(self.p_value) and self.p_value < self.alpha

    def separated(self, a: str, b: str) -> bool:
        """The post-hoc test tells ``a`` and ``b`` apart (only after Friedman rejects)."""
        i, j = self.variants.index(a), self.variants.index(b)
        return self.rejects and abs(self.avg_rank[i] - self.avg_rank[j]) > self.cd

    def cliques(self) -> list[tuple[int, int]]:
        """Maximal runs (first, last) of variants sorted by average rank whose ranks lie within one
        CD of each other: the bars of a critical-difference diagram (only runs of two or more)."""
        order = np.argsort(self.avg_rank, kind="stable")
        r = self.avg_rank[order]
        out: list[tuple[int, int]] = []
        for i in range(len(r)):
            j = i
            while j + 1 < len(r) and r[j + 1] - r[i] <= self.cd:
                j += 1
            if j > i and not any(a <= i and j <= b for a, b in out):
                out.append((i, j))
        return out


def friedman_nemenyi(scores: np.ndarray, variants: list[str], alpha: float = 0.05) -> RankTest:
    """``scores``: (tasks, variants), higher is better, no NaN (drop incomplete tasks first).
    Ranks within each task (1 = best, ties averaged), Friedman's chi-square with ``scipy``'s tie
    correction (needs three or more variants; two are compared with Wilcoxon's signed-rank test
    instead), and Nemenyi's critical difference."""
    scores = np.asarray(scores, float)
    n, k = scores.shape
    if k < 2 or n < 2:
        raise ValueError(f"a rank test needs at least 2 variants and 2 tasks, got {k} variants and {n} tasks")
    if not np.isfinite(scores).all():
        raise ValueError("scores contain NaN or inf: leave out the tasks some variant has no value for")
    ranks = np.vstack([sps.rankdata(-row, method="average") for row in scores])
    if k >= 3:
        stat, p = sps.friedmanchisquare(*scores.T)
    else:
        d = scores[:, 0] - scores[:, 1]
        if np.all(d == 0):
            stat, p = 0.0, 1.0
        else:
            res = sps.wilcoxon(scores[:, 0], scores[:, 1], zero_method="zsplit")
            stat, p = res.statistic, res.pvalue
    return RankTest(list(variants), ranks.mean(0), n, float(stat), float(p), nemenyi_critical_difference(k, n, alpha),
                    alpha)
