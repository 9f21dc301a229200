"""S's threshold by the prevention rule, from a recipe (``stage.safety_threshold_rule``), and
again from a trained S by ``tools/safety_threshold.py``, as a user runs them."""

from __future__ import annotations

import json

from conftest import TINY_SUPERVISED, cli_main

from tools.safety_threshold import main as safety_threshold


def test_the_prevention_rule_from_a_recipe_and_again_from_the_trained_s(tmp_path, capsys):
    run = tmp_path / "run"
    code, _, err = cli_main(
        ["run", "quickstart", "--quiet", f"run_dir={run}", "report=false",
         "stages=[record_demos,imitation,record_safety,safety]", *TINY_SUPERVISED,
         "record.safety_frames=480", "stage.safety.block_len=10",
         "stage.safety_threshold_rule=prevention", "stage.safety_false_takeover_cap=0.1"],
        capsys,
    )  # fmt: skip
    assert code == 0, err
    stage = json.loads((run / "safety" / "stage.json").read_text())["metrics"]
    assert stage["threshold_rule"] == "prevention"
    for key in ("test_pre_accident_recall", "test_false_takeovers"):
        assert 0 <= stage[key] <= 1
    # The tool rebuilds the stage's split and labels from the run: the same threshold by the
    # same rule, and the other rule beside it.
    out = tmp_path / "s.json"
    assert safety_threshold([str(run), "--cap", "0.1", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| prevention |" in table and "| unsafe |" in table
    figs = json.loads(out.read_text())
    assert figs["run"] == {"threshold": stage["threshold"], "rule": "prevention"}
    assert figs["prevention"]["threshold"] == stage["threshold"]
    assert figs["prevention"]["false_takeovers"] == stage["test_false_takeovers"]
    # a stricter cap can only take over less of safe driving
    assert safety_threshold([str(run), "--cap", "0", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["prevention"]["threshold"] <= stage["threshold"]
    # a directory that is not a run, a cap out of range: one line each, exit 2
    for args, says in (([str(tmp_path / "nothing")], "no config.yaml"),
                       ([str(run), "--cap", "2"], "out of range")):  # fmt: skip
        assert safety_threshold(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("safety_threshold: error:") and says in err, err
        assert len(err.splitlines()) == 1
