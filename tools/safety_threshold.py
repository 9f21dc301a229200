"""A trained S's threshold again, by either rule, without training S again.

Stage 4 chooses S's threshold on alternate validation blocks of the safety labels and reports
on the others (``steer_torchrl.stages.safety.calibrate``). This reruns that choice on a run's
own ``safety/safety.pt`` and ``record_safety/`` recordings, with the split and labels the stage
had (read from the run's ``config.yaml``), for each rule:

* ``unsafe``: ``--recall`` of the unsafe-labelled states (the stage's default);
* ``prevention``: ``--recall`` of the pre-accident states (safe-labelled, within
  ``--pre-accident`` decisions before an unsafe label: the car about to leave the road), taking
  over on at most ``--cap`` of the other safe driving.

Printed per rule: the threshold, the share of pre-accident states it warns, of safe driving it
takes over, and the unsafe states' recall and precision, all on the report's half. The
threshold is what ``rl.safety_threshold=T`` sets for stage 5 (``null``: the artifact's). The
first line names the run's own threshold. ``--json FILE`` writes the figures.

Examples:
    python tools/safety_threshold.py runs/quickstart
    python tools/safety_threshold.py runs/final --cap 0.02 --pre-accident 10 --json s.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere


def recalibrate(run_dir: Path, recall: float | None, pre_accident: int, cap: float) -> dict:
    """Both rules' thresholds and figures for ``run_dir``'s S (keys: ``run``, ``unsafe``,
    ``prevention``)."""
    from omegaconf import OmegaConf

    from steer_torchrl.artifacts import load_network
    from steer_torchrl.errors import UserError
    from steer_torchrl.pipeline.configs import safety_config_of
    from steer_torchrl.pipeline.nodes import frames_of
    from steer_torchrl.pipeline.paths import ARTIFACTS
    from steer_torchrl.pipeline.schema import RunSchema
    from steer_torchrl.stages.reward_induction import labelled_split
    from steer_torchrl.stages.safety import calibrate, training_labels

    if not (run_dir / "config.yaml").exists():
        raise UserError(f"{run_dir} has no config.yaml: give a recipe's run directory")
    # The schema's defaults fill settings a run made before them does not name.
    cfg = OmegaConf.merge(OmegaConf.structured(RunSchema), OmegaConf.load(run_dir / "config.yaml"))
    s, art = load_network(run_dir / ARTIFACTS["safety"], head="safety", what="the run's S")
    s.eval()
    labelled = frames_of(cfg, run_dir / ARTIFACTS["safety_labels"], progress=False)
    base = safety_config_of(cfg)
    if recall is not None:
        base = dataclasses.replace(base, unsafe_recall=recall)
    data = training_labels(labelled, base)  # the labels S trained on
    _, val_idx = labelled_split(data, base)
    out = {"run": {"threshold": art["extra"]["threshold"],
                   "rule": art["metrics"].get("threshold_rule", "unsafe")}}  # fmt: skip
    for rule in ("unsafe", "prevention"):
        cfg_r = dataclasses.replace(base, threshold_rule=rule, pre_accident=pre_accident,
                                    false_takeover_cap=cap)  # fmt: skip
        threshold, report = calibrate(s, data, labelled, val_idx, cfg_r)
        out[rule] = {"threshold": threshold, **report}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="the rules: " + __doc__.split("\n\n")[1].split(":", 1)[1].strip(),
    )
    ap.add_argument("run_dir", type=Path, help="a recipe's run directory with S (safety/)")
    ap.add_argument("--recall", type=float, default=None,
                    help="the recall to reach (default: the run's stage.unsafe_recall)")  # fmt: skip
    ap.add_argument("--pre-accident", type=int, default=5,
                    help="decisions before an unsafe label that count as pre-accident (5)")  # fmt: skip
    ap.add_argument("--cap", type=float, default=0.05,
                    help="the most of safe driving the prevention rule may take over (0.05)")  # fmt: skip
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    args = ap.parse_args(argv)
    from steer_torchrl.errors import UserError

    try:
        out = recalibrate(args.run_dir, args.recall, args.pre_accident, args.cap)
    except UserError as e:
        print(f"safety_threshold: error: {e}", file=sys.stderr)
        return 2
    print(f"{args.run_dir}: S's own threshold {out['run']['threshold']:.3f} "
          f"(rule {out['run']['rule']})")  # fmt: skip
    print("| rule | threshold | pre-accident warned | safe driving taken over | "
          "unsafe recall | unsafe precision | pre-accident states |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|")
    for rule in ("unsafe", "prevention"):
        r = out[rule]
        print(f"| {rule} | {r['threshold']:.3f} | {r['pre_accident_recall']:.3f} | "
              f"{r['false_takeovers']:.3f} | {r['unsafe_recall']:.3f} | "
              f"{r['unsafe_precision']:.3f} | {r['pre_accident_states']} |")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
