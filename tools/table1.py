"""Table 1 of the paper with error bars over seeds, and the truth columns beside it.

Reads ``<dir>/<arm>/seed<k>/metrics.csv`` (stage 5's per-epoch rows, as ``tools/run_arms.py``
copies them, or any tree of that shape) and writes ``<dir>/table1.md``:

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

Examples:
    python tools/table1.py results/table1/paper_plus
"""

from __future__ import annotations

import argparse
import csv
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
