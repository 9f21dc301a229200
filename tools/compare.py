"""Compare variants of stage 5 over seeds: one row per (variant, arm), 95% t intervals.

Each variant is ``NAME=DIR`` with ``DIR/<arm>/seed<k>/metrics.csv`` (as a sweep's
``--results`` writes them). For each variant and arm, a figure is first averaged over the chosen epochs of
each seed's run, then the mean over seeds and its 95% Student-t half-width are given
(``tools/table1.py``'s interval). Runs are compared on their first ``--frames`` frames only,
so a longer run can serve as the baseline of a shorter one: a run does not know its budget
(no schedule depends on it), so its first 4 500 frames are those of a 4 500-frame run.

Examples:
    python tools/compare.py truncate=results/table1/paper_plus \\
        terminal=results/restart/paper_plus/terminal --arms il random --frames 4500 \\
        --epochs 1-5 --out results/restart/paper_plus/comparison.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from tools.table1 import LABELS, _fmt, mean_ci, read_runs  # noqa: E402

METRICS = (
    ("accidents", "accidents / epoch", 1),
    ("restarts_stuck", "restarts stuck / epoch", 1),
    ("restarts_wrong_way", "restarts wrong way / epoch", 1),
    ("lane_fraction", "lane fraction", 3),
    ("avg_reward", "avg reward R", 3),
    ("reward_lane_balanced", "R balanced agreement", 3),
    ("takeover_fraction", "takeover fraction", 3),
)
#: More columns ``--metrics`` can name (any metrics.csv column works, titled by its name).
MORE = {
    "reward_recall_in_lane": ("R's recall in lane", 3),
    "reward_recall_out_of_lane": ("R's recall out of lane", 3),
    "avg_judge_reward": ("avg reward, round-1 R", 3),
    "reward_lane_agreement": ("R agreement", 3),
}


def _epochs(text: str) -> tuple[int, int]:
    lo, _, hi = text.partition("-")
    return int(lo), int(hi or lo)


def compare(variants: dict[str, Path], arms: list[str], frames: int, epochs: tuple[int, int],
            metrics=METRICS) -> str:  # fmt: skip
    lo, hi = epochs
    head = " | ".join(title for _, title, _ in metrics)
    lines = [f"| variant | arm | seeds | {head} |", "|---|---|---|" + "---:|" * len(metrics)]
    for name, root in variants.items():
        runs = read_runs(root)
        for arm in arms:
            seeds = {
                s: [r for r in rows if r["frames"] <= frames]
                for s, rows in sorted(runs.get(arm, {}).items())
            }
            seeds = {s: rows for s, rows in seeds.items() if len(rows) > hi}
            if not seeds:
                lines.append(f"| {name} | {LABELS.get(arm, arm)} | none | " + "— | " * len(metrics))
                continue
            cells = []
            for key, _, digits in metrics:
                per_seed = [
                    sum(r.get(key, float("nan")) for r in rows[lo : hi + 1]) / (hi + 1 - lo)
                    for rows in seeds.values()
                ]
                cells.append(_fmt(*mean_ci(per_seed)[:2], digits))
            lines.append(
                f"| {name} | {LABELS.get(arm, arm)} | {list(seeds)} | " + " | ".join(cells) + " |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("variants", nargs="+", help="NAME=DIR, DIR/<arm>/seed<k>/metrics.csv")
    parser.add_argument("--arms", nargs="+", default=["il"])
    parser.add_argument("--frames", type=int, default=4500, help="compare the first N frames")
    parser.add_argument("--epochs", type=_epochs, default=(1, 5), help="epochs averaged, e.g. 1-5")
    parser.add_argument("--out", type=Path, help="write the table here (default: print)")
    parser.add_argument("--metrics", nargs="+", metavar="COLUMN",
                        help="metrics.csv columns to compare (default: accidents, restarts, "
                        f"lane, R, R's balanced agreement, takeovers); e.g. {', '.join(MORE)}")  # fmt: skip
    args = parser.parse_args(argv)
    metrics = METRICS
    if args.metrics:
        known = {k: (title, digits) for k, title, digits in METRICS} | MORE
        metrics = tuple((k, *known.get(k, (k.replace("_", " "), 3))) for k in args.metrics)
    variants = {}
    for v in args.variants:
        name, sep, path = v.rpartition("=")  # names may hold "=", paths rarely do
        if not sep or not Path(path).is_dir():
            parser.error(f"variant {v!r} is not NAME=DIR with an existing DIR")
        variants[name] = Path(path)
    text = (
        f"Epochs {args.epochs[0]}–{args.epochs[1]} of each run's first {args.frames} frames; "
        "per seed the mean over those epochs, then the mean over seeds ± the 95% Student-t "
        "half-width.\n\n" + compare(variants, args.arms, args.frames, args.epochs, metrics)
    )
    if args.out is None:
        print(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
