"""The CLI's error contract and checkpoint safety: user errors exit 2, bugs exit 1, no pickles."""

import ast
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from conftest import cli_main

import steer_torchrl
from steer_torchrl import cli
from steer_torchrl.checkpoint import ArtifactError, load_artifact

PACKAGE = Path(steer_torchrl.__file__).parent


def _cli(*args, env=None, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "steer_torchrl.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


class _Payload:
    """Unpickling this runs code: it creates ``marker`` (what a tampered checkpoint would do)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _malicious(path: Path, marker: Path, **tensors) -> Path:
    torch.save({"stage": "imitation", **tensors, "payload": _Payload(marker)}, path)
    return path


def test_every_torch_load_in_the_package_is_weights_only():
    calls = []
    for py in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(py.read_text())):
            f = node.func if isinstance(node, ast.Call) else None
            if (
                isinstance(f, ast.Attribute)
                and f.attr == "load"
                and getattr(f.value, "id", "") == "torch"
            ):
                kw = {k.arg: k.value for k in node.keywords}
                safe = isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value
                calls.append((f"{py.relative_to(PACKAGE)}:{node.lineno}", safe is True))
    assert calls, "no torch.load found: the scan is broken"
    assert [c for c, safe in calls if not safe] == []


def test_a_malicious_checkpoint_is_refused_with_one_line(tmp_path):
    marker = tmp_path / "pwned"
    evil = _malicious(tmp_path / "policy.pt", marker)
    with pytest.raises(ArtifactError, match="refused to load") as err:
        load_artifact(evil, "policy")
    assert "\n" not in str(err.value) and not marker.exists()
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")  # damage is not an attack
    with pytest.raises(ArtifactError, match=r"cannot read policy \(UnpicklingError\)"):
        load_artifact(tmp_path / "junk.pt", "policy")
    # Through the CLI, as a user would meet it: one line, exit 2, and the code never ran.
    res = _cli("record", "corrections", "--policy", str(evil), "--frames", "5", "--out",
               str(tmp_path / "c.mcap"), "--quiet")  # fmt: skip
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "refused to load" in lines[0] and str(evil) in lines[0]
    assert not marker.exists()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from steer_torchrl.data.frames import FrameDataset
    from steer_torchrl.data.recording.reader import read_recordings
    from steer_torchrl.session import record

    path = tmp_path_factory.mktemp("demos") / "demos.mcap"
    record("demos", path, frames=120, seed=3, progress=False)
    return FrameDataset(read_recordings(path))


def test_a_tampered_resume_checkpoint_is_refused_not_run(demos, tmp_path):
    from steer_torchrl.stages import ImitationConfig, TrainConfig, imitation

    marker = tmp_path / "pwned"
    _malicious(tmp_path / "checkpoint.pt", marker, epoch=0)
    cfg = ImitationConfig(train=TrainConfig(epochs=1, batch_size=16, block_len=40))
    with pytest.raises(ArtifactError, match="refused to load"):
        imitation(cfg, demos, tmp_path, progress=False)
    assert not marker.exists()


def test_imitation_with_its_progress_bar_prints_no_detach_warning(demos, tmp_path):
    from steer_torchrl.stages import ImitationConfig, TrainConfig, imitation

    cfg = ImitationConfig(train=TrainConfig(epochs=1, batch_size=16, block_len=40))
    torch.set_warn_always(True)  # torch warns once per process: make it warn every time
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            imitation(cfg, demos, tmp_path, progress=True)
    finally:
        torch.set_warn_always(False)
    assert [str(w.message) for w in caught if "detach" in str(w.message)] == []


def test_an_internal_error_is_exit_1_with_a_hint_and_debug_shows_the_traceback(monkeypatch, capsys):
    def buggy(args):
        return {}["lane"]  # a KeyError from a bug: not the user's input

    monkeypatch.setattr(cli, "_cmd_tracks", buggy)
    assert cli.main(["tracks"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error (KeyError: lane)" in err[0] and "--debug" in err[0]
    for argv in (["--debug", "tracks"], ["tracks", "--debug"]):
        assert cli.main(argv) == 1
        err = capsys.readouterr().err
        assert "Traceback (most recent call last)" in err and "buggy" in err, argv


def test_a_stopped_run_is_one_line_with_its_exit_code_and_sigterm_is_an_interrupt(
    monkeypatch, capsys
):
    # rl/loop.py raises RunStopped (a dead worker: 1; Ctrl-C: 130; SIGTERM: 143) with where
    # the checkpoint is; `run` and `rl` turn SIGTERM into an interrupt while they run, and
    # only then.
    import signal

    from steer_torchrl.errors import RunStopped

    def stopped(args):
        raise RunStopped("collector worker 0 died (killed by SIGKILL) at 10 of 60 frames", 1)

    def sigterm(args):
        assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None)
        signal.raise_signal(signal.SIGTERM)  # outside stage 5's loop: "interrupted"

    before = signal.getsignal(signal.SIGTERM)
    for command, argv in (("run", ["run", "quickstart"]), ("rl", ["rl", "--out", "r"])):
        for func, code, says in ((stopped, 1, "collector worker 0 died (killed by SIGKILL)"),
                                 (sigterm, 143, "interrupted")):  # fmt: skip
            monkeypatch.setattr(cli, f"_cmd_{command}", func)
            assert cli.main(argv) == code
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith(f"steer-torchrl {command}: {says}"), err
            assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize(
    "argv, expect",
    [
        (["record", "demos", "--frames", "0"], "--frames must be at least 1"),
        (["record", "demos", "--track", "monza"], "unknown track 'monza'; choose one of"),
        (["record", "demos", "--policy", "p.pt"], "--policy is for reward-labels and corrections"),
        (
            ["record", "corrections", "--policy", "p.pt", "--instructor", "keyboard"],
            "drop --instructor",
        ),
        (["drive", "--track", "monza"], "unknown track 'monza'; choose one of"),
        (["drive", "--lane", "left"], "--lane must be a lane number"),
    ],
)
def test_a_user_error_stays_one_line_with_exit_2(argv, expect, tmp_path, capsys):
    if argv[0] == "record":
        argv = [*argv, "--out", str(tmp_path / "x.mcap")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1
        and err[0].startswith(f"steer-torchrl {argv[0]}: error: ")
        and expect in err[0]
    )
    assert not (tmp_path / "x.mcap").exists()


def test_record_reward_labels_policy_must_be_one_that_drives(tmp_path, capsys):
    from steer_torchrl.artifacts import save_network
    from steer_torchrl.models import PaperCNN

    reward = save_network(PaperCNN(head="reward"), tmp_path / "reward.pt", "reward_induction")
    args = ["record", "reward-labels", "--policy", str(reward), "--out", str(tmp_path / "r.mcap")]
    assert cli.main(args) == 2
    assert "a reward network cannot drive" in capsys.readouterr().err


def test_record_reward_labels_with_a_q_network_driving(tmp_path):
    from steer_torchrl.artifacts import save_network
    from steer_torchrl.data import read_recordings
    from steer_torchrl.models import PaperCNN

    q = save_network(PaperCNN(head="q"), tmp_path / "q.pt", "rl")
    out = tmp_path / "r.mcap"
    assert cli.main(["record", "reward-labels", "--policy", str(q), "--frames", "20", "--out",
                     str(out), "--quiet"]) == 0  # fmt: skip
    td = read_recordings(out)
    assert td.shape == (20,) and bool(td["has_label"].all())  # the scripted labeller labels


def test_keyboard_without_a_display_is_one_line_and_exit_2(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("SDL_VIDEODRIVER", "DISPLAY",
                                                             "WAYLAND_DISPLAY")}  # fmt: skip
    out = tmp_path / "d.mcap"
    res = _cli("record", "demos", "--instructor", "keyboard", "--out", str(out), env=env)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs a display" in lines[0] and "Traceback" not in res.stderr
    assert not out.exists()
    # The scripted instructors need no display: they render offscreen.
    res = _cli("record", "safety", "--frames", "10", "--out", str(out), "--quiet", env=env)
    assert res.returncode == 0, res.stderr


@pytest.mark.parametrize(
    ("override", "says"),
    [
        # The cases, through the CLI's main: -10 is not a multiple of the batch,
        # and -50 is one, but what is wrong with both is the sign.
        ("rl.frames=-10", r"rl\.frames=-10 is out of range: frames to collect must be > 0$"),
        ("rl.frames=-50", r"rl\.frames=-50 is out of range: .*must be > 0$"),
        ("rl.epsilon=2", r"rl\.epsilon=2(\.0)? is out of range: .*must be in \[0, 1\]$"),
        (
            "rl.safety_threshold=2",
            r"rl\.safety_threshold=2(\.0)? is out of range: .*must be "
            r"in \[-1, 1\] or -inf or inf$",
        ),
        ("rl.pe_target=mean", "rl.pe_target must be"),
    ],
)
def test_out_of_range_stage_5_settings_are_one_line_at_show(override, says, capsys):
    code, _, err = cli_main(["show", "quickstart", override], capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and re.search(says, lines[0]) and "Traceback" not in err, lines


def _ranged_keys(cls: type, prefix: str = "") -> list[tuple[str, type, object]]:
    """(recipe key, field type, Range or None) of every numeric setting of a recipe."""
    import dataclasses
    import typing

    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += _ranged_keys(tp, f"{prefix}{f.name}.")
            continue
        args = [a for a in typing.get_args(tp) if a is not type(None)] or [tp]
        if args[0] in (int, float):
            out.append((f"{prefix}{f.name}", args[0], f.metadata.get("range")))
    return out


def _recipe_keys():
    from steer_torchrl.pipeline import RunSchema

    return _ranged_keys(RunSchema)


def _bad_value(tp: type, span) -> object:
    """A value just outside ``span``, above it where it has a top: an open bound itself, else
    one past a closed bound."""
    for bound, step in ((span.lt, 0), (span.le, 1), (span.gt, 0), (span.ge, -1)):
        if bound is not None:
            return tp(bound + step)
    raise AssertionError(f"{span} has no bound")


def test_every_numeric_recipe_setting_declares_its_range():
    keys = _recipe_keys()
    assert len(keys) > 80  # the walk found the recipe's settings
    # Seeds take any integer; everything else a recipe sets has its range beside the field.
    assert [k for k, _, span in keys if span is None and not k.endswith("seed")] == []


@pytest.mark.parametrize(
    ("key", "value"),
    [(k, _bad_value(tp, span)) for k, tp, span in _recipe_keys() if span is not None],
)
def test_a_value_out_of_its_range_is_one_line_naming_the_key_at_show(key, value, capsys):
    assert cli.main(["show", "quickstart", f"{key}={value}"]) == 2
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert out.out == "" and len(lines) == 1, lines  # no config printed before the error
    assert re.search(
        rf"{re.escape(key)}=\S+ is out of range: .*must be (in [\[(]|[<>])", lines[0]
    ), lines


@pytest.mark.parametrize("value", ["-inf", "inf", "-1", "1", "null"])
def test_a_safety_threshold_may_be_infinite_or_null(value, capsys):
    # -inf turns takeovers off (the TorchRL trainer example does), inf makes P drive always.
    assert cli.main(["show", "quickstart", f"rl.safety_threshold={value}"]) == 0
    assert f"safety_threshold: {value.replace('inf', '.inf') if 'inf' in value else value}" in (
        capsys.readouterr().out
    )


def test_show_into_a_closed_pipe_is_quiet_as_cat_is():
    # `steer-torchrl show quickstart | head -1`: the reader leaves early; no error, exit 0
    done = subprocess.run(
        ["bash", "-c", f"set -o pipefail; {sys.executable} -m steer_torchrl show quickstart"
         " | head -1"], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0 and done.stdout == "name: quickstart\n", done.stderr
    assert done.stderr == ""


@pytest.mark.parametrize(
    "resources, says",
    [
        ('{"collector_node": 0}', r"\['collector_node'\]=0 is out of range: .* must be > 0"),
        ("collector_node=1", r"expected JSON such as"),
        ("[1]", r"expected a JSON object"),
    ],
    ids=["zero", "not-json", "not-an-object"],
)
def test_rl_ray_worker_resources_errors_are_argparse_errors(resources, says, tmp_path, capsys):
    argv = ["rl", "--out", str(tmp_path / "r"), "--collector", "ray", "--ray-worker-resources"]
    with pytest.raises(SystemExit) as stop:
        cli.main([*argv, resources])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and re.search(says, err[-1]), err
    assert not (tmp_path / "r").exists()
