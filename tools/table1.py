"""Table 1 of the paper with error bars over seeds, and the truth columns beside it.

Reads ``<dir>/<arm>/seed<k>/metrics.csv`` (stage 5's per-epoch rows, as a sweep's
``--results`` copies them, or any tree of that shape) and writes ``<dir>/table1.md``:

* accidents per epoch over the paper's four periods (epochs 0-3, 3-12, 12-39, 39-120 of 120),
  scaled to the runs' length: with E epochs the boundaries are 0, E/40, E/10, 13E/40, E. An
  epoch partly inside a period counts with the fraction of it that lies inside (a weighted
  mean of the per-epoch figures, i.e. events assumed uniform within an epoch);
* the same for ``lane_fraction``, ``avg_reward``, ``reward_lane_balanced`` and
  ``takeover_fraction``;
* for each arm and period, the mean over seeds and a 95% Student-t interval over seeds
  (``mean +- t_{0.975, n-1} * sd / sqrt(n)``);
* P's own figures: the ``il`` arm's policy-evaluation epochs, in which P drives greedily
  (``policy_evaluation_fraction`` 1), over the same frames as an epoch;
* per period, whether IL + Safety < IL < Random holds in the means and whether the intervals
  are disjoint.

Where the runs were greedily evaluated (``rl.eval_every``: ``eval.csv`` and ``p_eval.json``
in each run), it also writes ``<dir>/evaluation.md`` and ``<dir>/evaluation.png``: each arm's
evaluation at the last frame all its runs reached, against P's own (greedy, and with the
training epsilon), and the checks "past the teacher", "no collapse" and "safety that prevents"
(:func:`evaluation`).

Examples:
    python tools/table1.py results/table1/paper_plus
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from steer_torchrl.rl.arms import ARMS  # noqa: E402

LABELS = {name: arm.label for name, arm in ARMS.items()}
ORDER = tuple(ARMS)
#: The paper's periods, in epochs of its 120.
PAPER_BOUNDS = (0, 3, 12, 39, 120)
COLUMNS = (
    ("accidents", "accidents per epoch", 1),
    ("lane_fraction", "lane fraction (truth)", 3),
    ("avg_reward", "average reward R(s)", 3),
    ("reward_lane_balanced", "R's balanced agreement with the lane truth", 3),
    ("takeover_fraction", "takeover fraction", 3),
)
# Student's t, 0.975 quantile, by degrees of freedom (1..30); beyond, the normal's 1.96.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def t975(df: int) -> float:
    return _T975[df - 1] if df <= len(_T975) else 1.96


def read_runs(root: Path) -> dict[str, dict[int, list[dict[str, float]]]]:
    """``{arm: {seed: rows}}`` from ``root/<arm>/seed<k>/metrics.csv``."""
    runs: dict[str, dict[int, list[dict[str, float]]]] = {}
    for path in sorted(root.glob("*/seed*/metrics.csv")):
        arm, seed = path.parent.parent.name, int(path.parent.name.removeprefix("seed"))
        with path.open() as f:
            rows = [{k: float(v) if v not in ("", "nan") else math.nan for k, v in r.items()}
                    for r in csv.DictReader(f)]  # fmt: skip
        if rows:
            runs.setdefault(arm, {})[seed] = rows
    return runs


def periods(n_epochs: int) -> list[tuple[float, float]]:
    """The paper's four periods scaled to ``n_epochs``."""
    b = [x * n_epochs / PAPER_BOUNDS[-1] for x in PAPER_BOUNDS]
    return list(zip(b[:-1], b[1:]))


def period_mean(rows: list[dict[str, float]], key: str, lo: float, hi: float) -> float:
    """The mean of ``key`` over epochs [lo, hi), each epoch weighted by its overlap."""
    total = weight = 0.0
    for e, row in enumerate(rows):
        w = max(0.0, min(hi, e + 1) - max(lo, e))
        if w > 0 and not math.isnan(row.get(key, math.nan)):
            total, weight = total + w * row[key], weight + w
    return total / weight if weight else math.nan


def mean_ci(values: list[float]) -> tuple[float, float, int]:
    """Mean, the 95% t half-width over seeds (nan with one seed) and the number of seeds."""
    values = [v for v in values if not math.isnan(v)]
    if not values:
        return math.nan, math.nan, 0
    m = statistics.fmean(values)
    if len(values) < 2:
        return m, math.nan, 1
    return m, t975(len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values)), len(values)


def _fmt(m: float, h: float, digits: int) -> str:
    if math.isnan(m):
        return "—"
    return f"{m:.{digits}f}" if math.isnan(h) else f"{m:.{digits}f} ± {h:.{digits}f}"


def policy_rows(runs) -> list[dict[str, float]]:
    """P's own epochs: the ``il`` arm's epochs in which P drove throughout (policy evaluation),
    one set per seed (``il_safety``'s where there is no ``il``: with the same seed P drives
    the same episodes in both, so taking both would count each twice)."""
    arm = "il" if "il" in runs else "il_safety"
    return [
        row
        for rows in runs.get(arm, {}).values()
        for row in rows
        if row.get("policy_evaluation_fraction", 0.0) == 1.0
    ]


def table(root: Path) -> str:
    runs = read_runs(root)
    if not runs:
        raise SystemExit(f"error: no <arm>/seed<k>/metrics.csv under {root}")
    n_epochs = min(len(rows) for seeds in runs.values() for rows in seeds.values())
    frames = {
        int(rows[n_epochs - 1]["frames"]) for seeds in runs.values() for rows in seeds.values()
    }
    spans = periods(n_epochs)
    arms = [a for a in ORDER if a in runs] + sorted(set(runs) - set(ORDER))
    seeds = {a: sorted(runs[a]) for a in arms}
    head = " | ".join(f"epochs {lo:g}–{hi:g}" for lo, hi in spans)
    epoch_frames = int(next(iter(next(iter(runs.values())).values()))[0]["frames"])
    out = [
        f"# Table 1 with 95% intervals over seeds ({root})",
        "",
        f"Arms and seeds: {', '.join(f'{LABELS.get(a, a)} {seeds[a]}' for a in arms)}. "
        f"Each run: {n_epochs} epochs of {epoch_frames} frames ({sorted(frames)} frames "
        "read). The paper's periods (epochs 0–3, 3–12, 12–39, 39–120 of 120) scaled to "
        f"{n_epochs} epochs; an epoch partly inside a period counts with the fraction inside. "
        "Cells: mean over seeds ± the 95% Student-t half-width (t₀.₉₇₅ with n−1 degrees of "
        "freedom × sd / √n). Accidents are truth's off-road and crash events. The IL arms' "
        "policy-evaluation epochs are P driving greedily; P alone is those epochs of the IL "
        "arm, one set per seed, and P does not learn, so its figure is the same in every "
        "period.",
        "",
    ]
    p = policy_rows(runs)
    for key, title, digits in COLUMNS:
        out += [f"## {title}", "", f"| arm | {head} |", "|---|" + "---:|" * len(spans)]
        for arm in arms:
            cells = [
                _fmt(*mean_ci([period_mean(r, key, lo, hi) for r in runs[arm].values()])[:2],
                     digits)
                for lo, hi in spans
            ]  # fmt: skip
            out.append(f"| {LABELS.get(arm, arm)} | " + " | ".join(cells) + " |")
        if p and key != "takeover_fraction":
            m, h, n = mean_ci([r[key] for r in p])
            out.append(
                f"| P alone, per epoch in any period ({n} epochs of {epoch_frames} frames) | "
                + " | ".join([_fmt(m, h, digits)] * len(spans)) + " |"
            )  # fmt: skip
        out.append("")
    out += ["## Does IL + Safety < IL < Random hold (accidents)?", ""]
    if all(a in runs for a in ("random", "il", "il_safety")):
        for lo, hi in spans:
            s = {a: mean_ci([period_mean(r, "accidents", lo, hi) for r in runs[a].values()])
                 for a in ("il_safety", "il", "random")}  # fmt: skip
            means = s["il_safety"][0] < s["il"][0] < s["random"][0]
            ci = means and all(  # upper end of the lower arm below the lower end of the upper
                s[a][0] + s[a][1] < s[b][0] - s[b][1]
                for a, b in (("il_safety", "il"), ("il", "random"))
            )
            verdict = (
                "holds, intervals disjoint" if ci
                else "holds in the means, intervals overlap" if means
                else "does not hold in the means"
            )  # fmt: skip
            detail = ", ".join(f"{LABELS[a]} {_fmt(*s[a][:2], 1)}" for a in s)
            out.append(f"- epochs {lo:g}–{hi:g}: {verdict} ({detail})")
    else:
        out.append("- needs the random, il and il_safety arms")
    return "\n".join(out) + "\n"


EVAL_FIGURES = (
    ("eval_avg_reward", "R", 3),
    ("eval_lane_fraction", "lane fraction", 3),
    ("eval_accidents_per_1k", "accidents / 1k decisions", 2),
    ("eval_takeover_fraction", "takeover fraction", 3),
    ("eval_accidents_warned_fraction", "accidents warned >= 5 ahead", 2),
)


def read_evals(root: Path) -> dict[str, dict[int, list[dict[str, float]]]]:
    """``{arm: {seed: eval rows}}`` from ``root/<arm>/seed<k>/eval.csv``."""
    runs: dict[str, dict[int, list[dict[str, float]]]] = {}
    for path in sorted(root.glob("*/seed*/eval.csv")):
        arm, seed = path.parent.parent.name, int(path.parent.name.removeprefix("seed"))
        with path.open() as f:
            rows = [{k: float(v) if v not in ("", "nan") else math.nan for k, v in r.items()}
                    for r in csv.DictReader(f)]  # fmt: skip
        if rows:
            runs.setdefault(arm, {})[seed] = rows
    return runs


def p_figures(p_eval: dict, runs: int | None = None) -> dict[str, tuple[float, float, int]]:
    """P's figures with 95% intervals: R and lane fraction over its evaluation runs (t), the
    accident rate over its decisions (Poisson, normal approximation). ``runs``: only the first
    this many runs (the starts the agents' evaluations share)."""
    detail = p_eval["runs_detail"][:runs]
    decisions = sum(d["decisions"] for d in detail)
    accidents = sum(d["accidents"] for d in detail)
    half = 1.96 * math.sqrt(max(accidents, 1)) * 1000 / decisions
    return {
        "eval_avg_reward": mean_ci([d["mean_reward"] for d in detail]),
        "eval_lane_fraction": mean_ci([d["in_designated_lane"] for d in detail]),
        "eval_accidents_per_1k": (1000 * accidents / decisions, half, len(detail)),
        "decisions": (decisions, math.nan, len(detail)),
    }


def _poisson_cdf(k: int, mean: float) -> float:
    """P(X <= k) for a Poisson ``mean`` (summed in log space: exact for the counts here)."""
    if k < 0:
        return 0.0
    if mean <= 0:
        return 1.0
    logs = [-mean + i * math.log(mean) - math.lgamma(i + 1) for i in range(k + 1)]
    top = max(logs)
    return min(1.0, math.exp(top) * sum(math.exp(v - top) for v in logs))


def poisson_interval(k: int, alpha: float = 0.05) -> tuple[float, float]:
    """The exact (Garwood) ``1 - alpha`` interval of a Poisson mean from ``k`` events: the
    means at which ``k`` or more (lower end) and ``k`` or fewer (upper end) events have
    probability ``alpha / 2``. With 0 events it is [0, 3.69]: no event seen is not a rate of 0."""

    def solve(f, lo: float, hi: float) -> float:  # f falls from >0 to <0 on [lo, hi]
        for _ in range(200):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
        return (lo + hi) / 2

    top = k + 20 * math.sqrt(k + 1) + 20
    lower = 0.0 if k == 0 else solve(lambda m: alpha / 2 - (1 - _poisson_cdf(k - 1, m)), 0, top)
    upper = solve(lambda m: _poisson_cdf(k, m) - alpha / 2, 0, top)
    return lower, upper


def rate_below_p(k1: int, n1: float, k2: int, n2: float) -> float:
    """The exact one-sided p-value of "rate 1 is below rate 2" from ``k1`` events in exposure
    ``n1`` and ``k2`` in ``n2``: given ``k1 + k2`` events, ``k1`` is binomial with success
    ``n1 / (n1 + n2)`` where the rates are equal; p = P(K <= k1)."""
    n, q = k1 + k2, n1 / (n1 + n2)
    if n == 0:
        return 1.0
    if q >= 1.0:
        return 1.0
    terms = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)
             + i * math.log(q) + (n - i) * math.log1p(-q) for i in range(k1 + 1)]  # fmt: skip
    return min(1.0, sum(math.exp(t) for t in terms))


def pooled_accidents(runs: dict[int, list[dict[str, float]]], first: int = 0) -> tuple[int, int]:
    """``(accidents, epochs)`` summed over seeds, over the epochs Q drove
    (``policy_evaluation_fraction`` 0) from epoch ``first`` on."""
    rows = [r for seed in runs.values() for e, r in enumerate(seed)
            if e >= first and r.get("policy_evaluation_fraction", 0.0) == 0.0]  # fmt: skip
    return int(round(sum(r["accidents"] for r in rows))), len(rows)


def _pooled_line(metrics, lo: int, what: str) -> str:
    """IL + Safety against IL on their accidents pooled over seeds from epoch ``lo``, with
    exact Poisson intervals per epoch and the exact test of a lower rate."""
    (k1, e1), (k2, e2) = (pooled_accidents(metrics[a], lo) for a in ("il_safety", "il"))
    if not e1 or not e2:
        return f"  Pooled over seeds, {what}: no Q-driven epoch."
    (l1, u1), (l2, u2) = poisson_interval(k1), poisson_interval(k2)
    return (f"  Pooled over seeds, {what}: IL + Safety {k1} accidents in {e1} epochs "
            f"({k1 / e1:.2f} an epoch, exact Poisson 95% {l1 / e1:.2f}–{u1 / e1:.2f}) against "
            f"IL's {k2} in {e2} ({k2 / e2:.2f}, {l2 / e2:.2f}–{u2 / e2:.2f}); disjoint: "
            f"{u1 / e1 < l2 / e2}; exact one-sided p of a lower rate: "
            f"{rate_below_p(k1, e1, k2, e2):.3f}.")  # fmt: skip


def _disjoint_above(a: tuple[float, float, int], b: tuple[float, float, int]) -> bool:
    return a[0] - a[1] > b[0] + b[1]


def evaluation(root: Path) -> str | None:
    """The greedy evaluations' table (``evaluation.md``), or None where no run has one."""
    evals = read_evals(root)
    p_files = sorted(root.glob("*/seed*/p_eval.json"))
    if not evals or not p_files:
        return None
    p_eval = json.loads(p_files[0].read_text())
    arms = [a for a in ORDER if a in evals] + sorted(set(evals) - set(ORDER))
    last = {a: min(rows[-1]["frames"] for rows in evals[a].values()) for a in arms}
    at = {a: [next(r for r in rows if r["frames"] == last[a]) for rows in evals[a].values()]
          for a in arms}  # fmt: skip
    for a in arms:  # tools/eval_final.py's evaluation on P's starts, where every seed has one
        finals = [root / a / f"seed{seed}" / "eval_final.json" for seed in evals[a]]
        if all(f.exists() for f in finals):
            at[a] = [json.loads(f.read_text()) for f in finals]
            last[a] = min(r["frames"] for r in at[a])
    stats = {a: {k: mean_ci([r[k] for r in at[a]]) for k, _, _ in EVAL_FIGURES} for a in arms}
    n_runs = int(min(r["eval_runs"] for a in arms for r in at[a]))
    decisions = int(min(r["eval_decisions"] for a in arms for r in at[a]))
    out = [
        f"# Greedy evaluation ({root})",
        "",
        f"Each run's last evaluation (the frames below; by `tools/eval_final.py` where it ran): "
        f"epsilon 0, no learning, the arm's safety module, {n_runs} fixed starts "
        f"({decisions} decisions) shared by every arm. "
        "Cells: mean over seeds ± the 95% Student-t half-width. P does not learn: it is "
        f"evaluated once, by the same protocol over {p_eval['greedy']['p_runs']} starts "
        f"({p_eval['greedy']['p_decisions']} decisions; the first {n_runs} are the agents'), "
        "greedy and with the training epsilon; its R and lane fraction carry a t interval over "
        "its runs, its accident rate a Poisson interval over its decisions. R is the learned "
        "reward, lane fraction and accidents are truth's.",
        "",
        "| who | seeds | frames | " + " | ".join(n for _, n, _ in EVAL_FIGURES) + " |",
        "|---|---:|---:|" + "---:|" * len(EVAL_FIGURES),
    ]
    for a in arms:
        cells = [_fmt(*stats[a][k][:2], d) for k, _, d in EVAL_FIGURES]
        out.append(f"| {LABELS.get(a, a)} | {len(at[a])} | {last[a]:.0f} | " + " | ".join(cells)
                   + " |")  # fmt: skip
    best = {}  # tools/eval_final.py --best: q_best.pt (selected by R) on P's starts
    for a in arms:
        files = [root / a / f"seed{seed}" / "eval_final_best.json" for seed in evals[a]]
        if all(f.exists() for f in files):
            rows = [json.loads(f.read_text()) for f in files]
            best[a] = {k: mean_ci([r[k] for r in rows]) for k, _, _ in EVAL_FIGURES}
            cells = [_fmt(*best[a][k][:2], d) for k, _, d in EVAL_FIGURES]
            frames = "–".join(f"{v:.0f}" for v in sorted({min(r["frames"] for r in rows),
                                                            max(r["frames"] for r in rows)}))  # fmt: skip
            out.append(f"| {LABELS.get(a, a)}, best by R (`q_best.pt`) | {len(rows)} | {frames} | "
                       + " | ".join(cells) + " |")  # fmt: skip
    p_all = {}
    for mode in ("greedy", "epsilon"):
        p_all[mode] = p_figures(p_eval[mode])
        cells = [_fmt(*p_all[mode][k][:2], d) if k in p_all[mode] else "—"
                 for k, _, d in EVAL_FIGURES]  # fmt: skip
        out.append(f"| P, {mode} ({p_all[mode]['decisions'][2]} starts) | | | "
                   + " | ".join(cells) + " |")  # fmt: skip
    same = p_figures(p_eval["greedy"], n_runs)
    cells = [_fmt(*same[k][:2], d) if k in same else "—" for k, _, d in EVAL_FIGURES]
    out.append(f"| P, greedy, the agents' {n_runs} starts | | | " + " | ".join(cells) + " |")
    out += ["", "## Checks", ""]
    pg = p_all["greedy"]
    if "il_safety" in stats:
        s = stats["il_safety"]
        r_ok = _disjoint_above(s["eval_avg_reward"], pg["eval_avg_reward"])
        lane_ok = _disjoint_above(s["eval_lane_fraction"], pg["eval_lane_fraction"])
        acc = s["eval_accidents_per_1k"]
        acc_ok = acc[0] <= pg["eval_accidents_per_1k"][0] + pg["eval_accidents_per_1k"][1]
        verdict = "met" if r_ok and lane_ok and acc_ok else "not met"
        out.append(f"- **Past the teacher** ({verdict}): IL + Safety's R "
                   f"{_fmt(*s['eval_avg_reward'][:2], 3)} against P's "
                   f"{_fmt(*pg['eval_avg_reward'][:2], 3)} (disjoint above: {r_ok}); lane "
                   f"{_fmt(*s['eval_lane_fraction'][:2], 3)} against "
                   f"{_fmt(*pg['eval_lane_fraction'][:2], 3)} ({lane_ok}); accidents / 1k "
                   f"{_fmt(*acc[:2], 2)} against P's {_fmt(*pg['eval_accidents_per_1k'][:2], 2)}"
                   f" (mean within P's interval or below: {acc_ok}).")  # fmt: skip
        if "il_safety" in best:
            b = best["il_safety"]
            out.append(f"  Its `q_best.pt` (the best in-training evaluation by R): R "
                       f"{_fmt(*b['eval_avg_reward'][:2], 3)}, lane "
                       f"{_fmt(*b['eval_lane_fraction'][:2], 3)}, accidents / 1k "
                       f"{_fmt(*b['eval_accidents_per_1k'][:2], 2)} (past P on R and lane, "
                       f"disjoint: {_disjoint_above(b['eval_avg_reward'], pg['eval_avg_reward'])}"
                       f", {_disjoint_above(b['eval_lane_fraction'], pg['eval_lane_fraction'])})."
                       )  # fmt: skip
        n_il = int(at["il_safety"][0]["eval_runs"])
        p_same = p_figures(p_eval["greedy"], n_il)["eval_avg_reward"][0]
        paired = [row["eval_avg_reward"] - p_same for row in at["il_safety"]]
        out.append(f"  On the same {n_il} starts, IL + Safety's R minus P's: "
                   f"{_fmt(*mean_ci(paired)[:2], 3)} over {len(paired)} seeds.")  # fmt: skip
    metrics = read_runs(root)
    pe = p_all["epsilon"]["eval_accidents_per_1k"]
    for a in ("il_safety", "il"):
        first = []
        for rows in metrics.get(a, {}).values():
            prev = 0.0
            for row in rows:
                if row.get("policy_evaluation_fraction", 1.0) == 0.0:
                    first.append((row["accidents"] * 1000 / (row["frames"] - prev),
                                  row["lane_fraction"]))  # fmt: skip
                    break
                prev = row["frames"]
        if first:
            acc = mean_ci([f[0] for f in first])
            lane = mean_ci([f[1] for f in first])
            acc_ok = acc[0] <= pe[0] + pe[1]
            lane_ok = lane[0] >= p_all["epsilon"]["eval_lane_fraction"][0] - \
                p_all["epsilon"]["eval_lane_fraction"][1]  # fmt: skip
            out.append(f"- **No collapse, {LABELS[a]}** ({'met' if acc_ok and lane_ok else 'not met'}"
                       f"): the first Q-driven epoch's training accidents / 1k "
                       f"{_fmt(*acc[:2], 2)} against P with epsilon's {_fmt(*pe[:2], 2)}; "
                       f"lane {_fmt(*lane[:2], 3)} against "
                       f"{_fmt(*p_all['epsilon']['eval_lane_fraction'][:2], 3)}.")  # fmt: skip
    if "random" in stats and "random_safety" in stats:
        rs, r0 = (
            stats["random_safety"]["eval_accidents_per_1k"],
            stats["random"]["eval_accidents_per_1k"],
        )
        out.append(f"- **Safety that prevents, Random** ({'met' if rs[0] <= r0[0] / 2 else 'not met'}"
                   f"): Random + Safety {_fmt(*rs[:2], 2)} accidents / 1k against Random's "
                   f"{_fmt(*r0[:2], 2)} (at most half: {rs[0] <= r0[0] / 2}).")  # fmt: skip
    if "il" in metrics and "il_safety" in metrics:
        n_epochs = min(len(r) for seeds in metrics.values() for r in seeds.values())
        spans = [(lo, hi) for lo, hi in periods(n_epochs)]
        cmp = []
        for lo, hi in spans:
            s = {a: mean_ci([period_mean(r, "accidents", lo, hi) for r in metrics[a].values()])
                 for a in ("il_safety", "il")}  # fmt: skip
            cmp.append((lo, hi, s["il_safety"], s["il"]))
        after = [c for c in cmp if c[1] > 1]  # periods that reach past the hand-off epoch
        below = all(c[2][0] < c[3][0] for c in after)
        disjoint = after[-1][2][0] + after[-1][2][1] < after[-1][3][0] - after[-1][3][1]
        detail = "; ".join(f"epochs {lo:g}–{hi:g}: {_fmt(*a[:2], 1)} vs {_fmt(*b[:2], 1)}"
                           for lo, hi, a, b in after)  # fmt: skip
        out.append(f"- **Safety that prevents, IL** ({'met' if below and disjoint else 'not met'}"
                   f"): training accidents per epoch, IL + Safety vs IL ({detail}); below in "
                   f"every period: {below}; disjoint in the last: {disjoint}.")  # fmt: skip
        # Counts mostly 0: a t interval over seeds that are all 0 is [0, 0], which claims a
        # certainty the runs do not hold. The same runs' counts pooled, with exact intervals,
        # beside the check (its verdict is the t intervals' above).
        out.append(_pooled_line(metrics, 0, "every epoch after the hand-off"))
        out.append(_pooled_line(metrics, math.ceil(spans[-1][0]),
                                f"the last period's whole epochs ({math.ceil(spans[-1][0])} on)"))  # fmt: skip
    _plot_evaluation(evals, arms, pg, root / "evaluation.png")
    out += ["", "![greedy evaluation](evaluation.png)"]
    return "\n".join(out) + "\n"


def _plot_evaluation(evals, arms, pg, path: Path) -> None:
    """Evaluation R and lane fraction against frames, mean and 95% band over seeds; P's line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, (key, title) in zip(axes, (("eval_avg_reward", "R (learned reward)"),
                                       ("eval_lane_fraction", "lane fraction (truth)"))):  # fmt: skip
        for a in arms:
            frames = sorted({r["frames"] for rows in evals[a].values() for r in rows})
            pts = [(f, mean_ci([r[key] for rows in evals[a].values() for r in rows
                                if r["frames"] == f])) for f in frames]  # fmt: skip
            pts = [(f, m, 0.0 if math.isnan(h) else h) for f, (m, h, _) in pts]
            xs, ms, hs = zip(*pts)
            ax.plot(xs, ms, marker="o", label=LABELS.get(a, a))
            ax.fill_between(xs, [m - h for m, h in zip(ms, hs)], [m + h for m, h in zip(ms, hs)],
                            alpha=0.15)  # fmt: skip
        m, h, _ = pg[key]
        ax.axhspan(m - h, m + h, color="k", alpha=0.08)
        ax.axhline(m, color="k", ls="--", label="P (greedy)")
        ax.set_xlabel("frames")
        ax.set_title(title)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="<dir>/<arm>/seed<k>/metrics.csv")
    parser.add_argument("--stdout", action="store_true", help="print instead of writing")
    args = parser.parse_args(argv)
    for root in args.dirs:
        text = table(root)
        if args.stdout:
            print(text)
        else:
            (root / "table1.md").write_text(text)
            print(f"wrote {root / 'table1.md'}")
        ev = evaluation(root)
        if ev is not None:
            if args.stdout:
                print(ev)
            else:
                (root / "evaluation.md").write_text(ev)
                print(f"wrote {root / 'evaluation.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
