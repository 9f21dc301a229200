import os

# pygame-ce renders black frames under "dummy"; the keyboard instructor needs "offscreen".
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


#: Stage 5 on tiny budgets: 10-frame batches and epochs, 4-sample minibatches, one update per
#: 2 frames, policy evaluation for the first 10 frames.
#: The supervised stages at a tiny budget, as the recipe tests run them (each adds its own rl.*).
TINY_SUPERVISED = [
    "record.demos_frames=160",
    "record.reward_frames=120",
    "record.safety_frames=120",
    "stage.imitation.epochs=1",
    "stage.reward.epochs=1",
    "stage.safety.epochs=1",
    "stage.imitation.block_len=30",
    "stage.reward.block_len=30",
    "stage.safety.block_len=30",
]

TINY_RL = dict(
    frames=30,
    epoch_frames=10,
    frames_per_batch=10,
    checkpoint_frames=10,
    policy_eval_frames=10,
    batch_size=4,
    learning_starts=10,
    utd=0.5,
    target_update_interval=5,
)


def random_nets(directory, threshold: float) -> dict[str, str]:
    """Randomly initialised P, R, S artifacts (seed 3) in ``directory``; S's stored threshold
    ``threshold`` (2 makes every state unsafe; 0.05 splits S's random scores)."""
    from steer_torchrl.artifacts import random_networks

    return random_networks(directory, threshold)


def stopped_at(line: str, pattern: str, checkpoint) -> int:
    """The frame count a run's one stop line names, after checking the line says what to do.

    ``pattern`` must match the whole line, with the frame count at which the checkpoint was
    saved as its second-to-last group and the checkpoint's path as its last; the checkpoint on
    disk must hold that frame count, so that rerunning the command resumes from it.
    """
    import re

    from steer_torchrl.checkpoint import load_artifact

    said = re.fullmatch(pattern, line)
    assert said and said.groups()[-1] == str(checkpoint), line
    at = int(said.groups()[-2])
    assert load_artifact(checkpoint)["frames"] == at, line
    return at


def cli_main(args, capsys) -> tuple[int, str, str]:
    """``steer-torchrl ARGS`` in this process: the CLI's ``main``, the console script's code
    after its imports (a process of its own costs ~7 s of imports a case). The exit code, what
    it printed to stdout and to stderr. The tests that run the command itself keep it honest."""
    from steer_torchrl.cli import main

    capsys.readouterr()
    try:
        code = main([str(a) for a in args])
    except SystemExit as exit:  # argparse's errors
        code = exit.code
    out, err = capsys.readouterr()
    return code, out, err


def stderr_once_stopped(proc, timeout: float, who: str, after: str):
    """``proc``'s stderr once it has exited; fails the test (after killing it) if it is still
    running ``timeout`` s later: "``who`` did not stop within ``timeout`` s of ``after``"."""
    import subprocess

    import pytest

    try:
        return proc.communicate(timeout=timeout)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"{who} did not stop within {timeout} s of {after}")
