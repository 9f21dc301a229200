"""A comparison of stage-5 settings: greedy evaluation by setting and arm, at equal frames
and at equal training time, from ``<root>/<setting>/<arm>/seed<k>/eval.csv`` (the frozen-trunk
comparison in ``results/frozen``, the screening of candidates in ``results/screen``).

Each setting's runs come from a sweep with ``rl.eval_every`` on (one P, R, S; the
same seeds and budget; only the swept settings differ). Per (setting, arm): the
evaluation at the last frame every run reached, mean ± 95% t interval over seeds, and the
training seconds it took (evaluations excluded); then every setting at the training time of
the fastest setting's last evaluation (each run's last evaluation by then). P's own figures
(``p_eval.json``, greedy and with the training epsilon) are the yardstick.

At equal frames each row also gives the hand-off: the first Q-driven epoch's training
accidents per 1 000 frames and lane fraction (``metrics.csv``), where P drove before it.

``--pe-curve`` reads ``metrics.csv`` only (runs without evaluations): for each setting and seed,
Q's average value at the end of policy evaluation (the last epoch P drove) against P's own
value under R in that epoch, R̄ / (1 - gamma), with the updates it took and the first
Q-driven epoch's agreement with P and accidents: how far policy evaluation got.

Examples:
    python tools/frozen_table.py results/frozen --out results/frozen/table.md
    python tools/frozen_table.py results/screen --frames-only --out results/screen/table.md
    python tools/frozen_table.py results/screen/pe_curve --pe-curve
    python tools/frozen_table.py results/screen_handoff --final --seeds 0,1,2 --paired-with paper_plus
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

from tools.table1 import _fmt, mean_ci, read_runs  # noqa: E402

FIGURES = (
    ("eval_avg_reward", "R", 3),
    ("eval_lane_fraction", "lane", 3),
    ("eval_accidents_per_1k", "accidents / 1k", 1),
    ("eval_takeover_fraction", "takeovers", 3),
)
ARM_LABELS = {"il_safety": "IL + Safety", "random_safety": "Random + Safety", "il": "IL",
              "random": "Random"}  # fmt: skip


def read(
    root: Path, final: bool = False, seeds: set[int] | None = None
) -> dict[str, dict[str, dict[int, list[dict[str, float]]]]]:
    """``{setting: {arm: {seed: eval rows}}}``. ``final``: each run's one row is its final Q
    on P's fixed starts (``eval_final.json``, ``tools/eval_final.py``), with the training
    seconds of its last in-training evaluation; runs without one are left out. ``seeds``:
    only these."""
    out: dict = {}
    for path in sorted(root.glob("*/*/seed*/eval.csv")):
        seed = int(path.parent.name.removeprefix("seed"))
        if seeds is not None and seed not in seeds:
            continue
        arm, setting = path.parent.parent.name, path.parent.parent.parent.name
        with path.open() as f:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        if final:
            done = path.parent / "eval_final.json"
            if not rows or not done.exists():
                continue
            row = {k: float(v) for k, v in json.loads(done.read_text()).items()}
            rows = [{**row, "train_seconds": rows[-1]["train_seconds"]}]
        if rows:
            out.setdefault(setting, {}).setdefault(arm, {})[seed] = rows
    return out


def _cells(rows: list[dict[str, float]]) -> list[str]:
    cells = []
    for key, _, digits in FIGURES:
        m, h, _ = mean_ci([r[key] for r in rows])
        cells.append(_fmt(m, h, digits))
    return cells


def _handoff(root: Path, setting: str, arm: str, seeds: set[int] | None = None) -> list[str]:
    """The first Q-driven epoch's training accidents / 1k frames and lane fraction."""
    first = []
    for seed, rows in read_runs(root / setting).get(arm, {}).items():
        if seeds is not None and seed not in seeds:
            continue
        prev = 0.0
        for row in rows:
            if row.get("policy_evaluation_fraction", 1.0) == 0.0:
                first.append(
                    (1000 * row["accidents"] / (row["frames"] - prev), row["lane_fraction"])
                )
                break
            prev = row["frames"]
    if not first or not any(r.get("policy_evaluation_fraction", 0.0) == 1.0
                            for rows in read_runs(root / setting)[arm].values() for r in rows):  # fmt: skip
        return ["—", "—"]
    return [
        _fmt(*mean_ci([a for a, _ in first])[:2], 1),
        _fmt(*mean_ci([b for _, b in first])[:2], 3),
    ]


def _paired(runs, baseline: str) -> list[str]:
    """Each setting minus ``baseline`` on the seeds both ran (the same seed: the same P's
    starts, the same exploration until the settings part), at each run's last row."""
    if baseline not in runs:
        raise SystemExit(f"error: no setting {baseline!r} under the root (have: {sorted(runs)})")
    keys = FIGURES[:2]
    lines = ["", f"## Paired with `{baseline}` (the seeds both ran; mean difference ± 95% t)", "",
             "| setting | arm | seeds | " + " | ".join(f"{n} minus" for _, n, _ in keys)
             + " | better on every seed |", "|---" * (4 + len(keys)) + "|"]  # fmt: skip
    for setting, arms in runs.items():
        if setting == baseline:
            continue
        for arm, seeds in arms.items():
            base = runs[baseline].get(arm, {})
            both = sorted(set(seeds) & set(base))
            if not both:
                continue
            cells, every = [], True
            for key, _, digits in keys:
                diffs = [seeds[k][-1][key] - base[k][-1][key] for k in both]
                every &= all(d > 0 for d in diffs)
                cells.append(_fmt(*mean_ci(diffs)[:2], digits))
            lines.append(f"| {setting} | {ARM_LABELS.get(arm, arm)} | {len(both)} | "
                         + " | ".join(cells) + f" | {'yes' if every else 'no'} |")  # fmt: skip
    return lines


def table(
    root: Path,
    frames_only: bool = False,
    final: bool = False,
    seeds: set[int] | None = None,
    baseline: str | None = None,
) -> str:
    runs = read(root, final, seeds)
    if not runs:
        raise SystemExit(f"error: no */<arm>/seed*/eval.csv under {root}: sweep stage 5 "
                         "(steer-torchrl run ... rl.eval_every=... -m rl.seed=... --results DIR) first")  # fmt: skip
    head = "| setting | arm | seeds | frames | train s | " + " | ".join(n for _, n, _ in FIGURES)
    rule = "|---" * (5 + len(FIGURES)) + "|"
    what = "each run's final Q on P's fixed starts" if final else "each run's last evaluation"
    lines = [f"## At equal frames ({what})", "",
             head + " | hand-off accidents / 1k | hand-off lane |", rule + "---|---|"]  # fmt: skip
    last_time = {}
    for setting, arms in runs.items():
        for arm, seeds in arms.items():
            frames = min(rows[-1]["frames"] for rows in seeds.values())
            at = [next(r for r in rows if r["frames"] == frames) for rows in seeds.values()]
            secs = statistics.median(r["train_seconds"] for r in at)
            last_time[setting, arm] = secs
            lines.append(f"| {setting} | {ARM_LABELS.get(arm, arm)} | {len(at)} | {frames:.0f} | "
                         f"{secs:.0f} | " + " | ".join(_cells(at) + _handoff(root, setting, arm, seeds))
                         + " |")  # fmt: skip
    if baseline is not None:
        lines += _paired(runs, baseline)
    if frames_only:
        return "\n".join(lines + _p_lines(root)) + "\n"
    lines += ["", "## At equal training time (the fastest setting's last evaluation)", ""]
    lines += [head + " |", rule]
    arms_all = sorted({arm for arms in runs.values() for arm in arms})
    for arm in arms_all:
        times = [t for (s, a), t in last_time.items() if a == arm]
        budget = min(times)
        for setting, arms in runs.items():
            if arm not in arms:
                continue
            at = []
            for rows in arms[arm].values():
                before = [r for r in rows if r["train_seconds"] <= budget * 1.05]
                at.append(before[-1] if before else rows[0])
            frames = statistics.median(r["frames"] for r in at)
            secs = statistics.median(r["train_seconds"] for r in at)
            lines.append(f"| {setting} | {ARM_LABELS.get(arm, arm)} | {len(at)} | {frames:.0f} | "
                         f"{secs:.0f} | " + " | ".join(_cells(at)) + " |")  # fmt: skip
    return "\n".join(lines + _p_lines(root)) + "\n"


def _p_lines(root: Path) -> list[str]:
    lines = []
    p_files = sorted(root.glob("*/*/seed*/p_eval.json"))
    if p_files:
        p = json.loads(p_files[0].read_text())
        lines += ["", "## P, the teacher (the same fixed starts; pooled over its runs)", ""]
        lines += ["| P | decisions | R | lane | accidents / 1k |", "|---|---|---|---|---|"]
        for name in ("greedy", "epsilon"):
            g = p[name]
            n = g["p_decisions"]
            acc = g["p_accidents_per_1k"]
            # Poisson 95% interval on the count, per 1k decisions (normal approximation)
            half = 1.96 * math.sqrt(max(g["p_accidents"], 1)) * 1000 / n
            lines.append(f"| {name} | {n} | {g['p_avg_reward']:.3f} | {g['p_lane_fraction']:.3f} "
                         f"| {acc:.2f} ± {half:.2f} |")  # fmt: skip
    return lines


def pe_curve(root: Path, gamma: float = 0.9) -> str:
    """Q at the end of policy evaluation against P's value, per ``<setting>/<arm>/seed<k>``."""
    lines = [
        f"| setting | arm | seed | updates | Q at the hand-off | P's value "
        f"R̄/(1-{gamma:g}) | ratio | agreement with P, last PE epoch → first Q epoch | "
        "first Q epoch's accidents |",
        "|---|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for path in sorted(root.glob("*/*/seed*/metrics.csv")):
        with path.open() as f:
            rows = [{k: float(v) for k, v in r.items() if v not in ("", "nan")}
                    for r in csv.DictReader(f)]  # fmt: skip
        pe = [r for r in rows if r.get("policy_evaluation_fraction", 0.0) > 0.0]
        if not pe or len(rows) <= len(pe):
            continue
        last, first_q = pe[-1], rows[len(pe)]
        value = last["avg_reward"] / (1.0 - gamma)
        arm, setting = path.parent.parent.name, path.parent.parent.parent.name
        lines.append(
            f"| {setting} | {ARM_LABELS.get(arm, arm)} | {path.parent.name.removeprefix('seed')} "
            f"| {last['updates']:.0f} | {last['avg_action_value']:.2f} | {value:.2f} | "
            f"{last['avg_action_value'] / value:.2f} | {last['q_p_agreement']:.2f} → "
            f"{first_q['q_p_agreement']:.2f} | {first_q['accidents']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="results/frozen (one folder per setting)")
    parser.add_argument("--out", type=Path, help="also write the table here")
    parser.add_argument("--frames-only", action="store_true",
                        help="only the equal-frames table (settings at one budget)")  # fmt: skip
    parser.add_argument("--pe-curve", action="store_true",
                        help="Q at the end of policy evaluation against P's value (metrics.csv)")  # fmt: skip
    parser.add_argument("--final", action="store_true",
                        help="each run's final Q on P's fixed starts (eval_final.json) in place "
                             "of its last in-training evaluation; implies --frames-only")  # fmt: skip
    parser.add_argument("--seeds", help="only these seeds, e.g. 0,1,2 (a baseline with more)")
    parser.add_argument("--paired-with", metavar="SETTING",
                        help="add each setting's R and lane minus this one's, seed by seed")  # fmt: skip
    args = parser.parse_args(argv)
    seeds = {int(x) for x in args.seeds.split(",")} if args.seeds else None
    if args.pe_curve:
        text = pe_curve(args.root)
    else:
        text = table(args.root, args.frames_only or args.final, args.final, seeds,
                     args.paired_with)  # fmt: skip
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
