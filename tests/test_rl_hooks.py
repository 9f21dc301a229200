"""Stage 5's loop hooks (steer_torchrl.rl.hooks): called where the module says, their loss
learns, their columns reach metrics.csv, their state survives a resume, a recipe names them."""

import csv
import json
import subprocess
import sys

import pytest
import torch
from conftest import TINY_RL, random_nets

from steer_torchrl.rl import RLConfig, rl
from steer_torchrl.rl.hooks import LoopHook, make_hooks

TINY = {**TINY_RL, "frames": 20}


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=0.05)


class Counting(LoopHook):
    """Counts batches and updates; ``push`` adds ``push * mean Q(s)^2`` to the loss."""

    def __init__(self, push: float = 0.0) -> None:
        self.batches = self.updates = 0
        self.frames: list[int] = []
        self.push = push
        self.result = self.q = None

    def on_start(self, loop):
        self.q = loop.q  # the learner's own Q, as the loop updates it

    def on_batch(self, batch, frames):
        assert ("next", "reward") in batch.keys(True)  # R(s) is written before the hook
        self.batches += 1
        self.frames.append(frames)

    def on_loss(self, sample, loss, evaluating):
        self.updates += 1
        if self.push:  # a term of the user's own: any differentiable function of Q's weights
            return loss + self.push * self.q(sample["observation"]).pow(2).mean()
        return loss

    def on_epoch(self, row):
        row["hook_batches"], row["hook_updates"] = self.batches, self.updates

    def on_end(self, result):
        self.result = result

    def state_dict(self):
        return {"batches": self.batches, "updates": self.updates}

    def load_state_dict(self, state):
        self.batches, self.updates = state["batches"], state["updates"]


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _q(path):
    return torch.load(path, weights_only=True)["state_dict"]


def test_hooks_are_called_where_the_loop_says_and_their_columns_reach_metrics(nets, tmp_path):
    hook = Counting()
    res = rl(RLConfig(arm="il_safety", **TINY), tmp_path / "a", **nets, progress=False,
             hooks=[hook])  # fmt: skip
    assert hook.frames == [10, 20] and hook.result is not None
    assert hook.result["artifact"] == res["artifact"]
    rows = _rows(tmp_path / "a" / "metrics.csv")
    assert [int(r["hook_batches"]) for r in rows] == [1, 2]
    # the updates the hook saw are the loop's own (cumulative per row)
    assert [int(r["hook_updates"]) for r in rows] == [int(r["updates"]) for r in rows]
    assert hook.updates == res["updates"] > 0


def test_a_hooks_loss_is_what_q_learns_and_an_identity_hook_changes_nothing(nets, tmp_path):
    cfg = RLConfig(arm="il", **TINY)
    rl(cfg, tmp_path / "plain", **nets, progress=False)
    rl(cfg, tmp_path / "same", **nets, progress=False, hooks=[Counting()])
    rl(cfg, tmp_path / "push", **nets, progress=False, hooks=[Counting(push=10.0)])
    plain, same, push = (_q(tmp_path / d / "q.pt") for d in ("plain", "same", "push"))
    assert all(torch.equal(plain[k], same[k]) for k in plain)
    assert any(not torch.equal(plain[k], push[k]) for k in plain)


def test_a_hooks_state_is_checkpointed_and_given_back_on_resume(nets, tmp_path):
    out = tmp_path / "run"
    rl(RLConfig(arm="il", **TINY), out, **nets, progress=False, hooks=[Counting()])
    again = Counting()  # a new process's hook: its counts come from the checkpoint
    rl(RLConfig(arm="il", **{**TINY, "frames": 30}), out, **nets, progress=False, hooks=[again])
    assert again.frames == [30] and again.batches == 3
    assert [int(r["hook_batches"]) for r in _rows(out / "metrics.csv")] == [1, 2, 3]
    with pytest.raises(ValueError, match="holds 1 hooks' state, this run has 0"):
        rl(RLConfig(arm="il", **{**TINY, "frames": 40}), out, **nets, progress=False)


def test_a_recipe_names_a_hook_by_class_path_and_a_wrong_one_is_one_line(nets, tmp_path):
    spec = {"_target_": "test_rl_hooks.Counting", "push": 0.0}
    assert isinstance(make_hooks([spec]).hooks[0], Counting)
    with pytest.raises(ValueError, match=r"cannot build hook 'no_such.Hook'"):
        make_hooks([{"_target_": "no_such.Hook"}])
    with pytest.raises(KeyError, match="needs a _target_"):
        make_hooks([{"push": 1.0}])
    # a recipe's wrong class path is refused when the recipe loads, in one line, exit 2
    bad = subprocess.run([sys.executable, "-m", "steer_torchrl", "show", "quickstart",
                          "rl.hooks=[{_target_: no_such.Hook}]"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    lines = bad.stderr.strip().splitlines()
    assert bad.returncode == 2 and len(lines) == 1, bad.stderr[-2000:]
    assert "rl.hooks: cannot import 'no_such.Hook'" in lines[0]


def test_the_rl_command_takes_a_hook_by_class_path(nets, tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "steer_torchrl", "rl", "--out", str(out), "--arm", "il",
           "--policy", nets["policy"], "--reward", nets["reward"], "--no-progress",
           "--hook", "steer_torchrl.rl.hooks.LoopHook"]  # fmt: skip
    for key, value in TINY.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1])["frames"] == 20
    bad = subprocess.run([*cmd, "--hook", "no_such.Hook", "--out", str(tmp_path / "bad")],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert "rl.hooks: cannot import 'no_such.Hook'" in bad.stderr.strip().splitlines()[-1]


def test_the_documented_hook_runs_as_written(nets, tmp_path):
    # docs/python-api.md's QPenalty, from its own text, at a tiny budget
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "python-api.md").read_text()
    block = next(b for b in page.split("```python")[1:] if "class QPenalty" in b)
    source = block.split("```")[0].split("\nrl(")[0]
    scope: dict = {}
    exec(source, scope)  # noqa: S102 -- the page's own code
    hook = scope["QPenalty"]()
    rl(RLConfig(arm="il", **TINY), tmp_path / "doc", nets["policy"], nets["reward"],
       progress=False, hooks=[hook])  # fmt: skip
    rows = _rows(tmp_path / "doc" / "metrics.csv")
    assert len(rows) == 2 and all(float(r["q_penalty"]) > 0 for r in rows)


class Rewards(LoopHook):
    """The rewards Q learns from (each update's sample) and the ones the batches carry."""

    def __init__(self) -> None:
        self.learnt: list[torch.Tensor] = []
        self.logged: list[torch.Tensor] = []
        self.taken: list[torch.Tensor] = []

    def on_batch(self, batch, frames):
        self.logged.append(batch["next", "reward"].flatten())
        self.taken.append(batch["safety", "takeover"].flatten())

    def on_loss(self, sample, loss, evaluating):
        self.learnt.append(sample["next", "reward"].flatten())  # the sampler's transitions
        return loss


def test_takeover_cost_charges_the_key_that_hands_the_car_over_and_only_it():
    from tensordict import TensorDict

    from steer_torchrl.rl import takeover_cost

    taken = torch.tensor([False, True, True, False, False, False])  # Q, P, P, Q, Q, Q drove
    done = torch.tensor([False, False, False, True, False, False])  # s_4 starts an episode
    frames = TensorDict(
        {"safety": {"takeover": taken[:, None]},
         "next": {"reward": torch.full((6, 1), 0.25), "done": done[:, None],
                  "observation": torch.arange(6.0)[:, None]}},
        [6],
    )  # fmt: skip
    asked = []

    def next_unsafe(obs):  # S's verdict on the states after row 3 (an episode's last) and 5
        asked.append(obs.flatten().tolist())
        return obs.flatten() == 5.0

    shaped = takeover_cost(frames, 2.0, next_unsafe)
    # row 0: Q's key, then P takes over; rows 1-2: P drove; row 3: Q, episode ends in a safe
    # state; row 4: Q, then Q drives on; row 5: Q, and S says the next state is unsafe
    assert shaped["next", "reward"].flatten().tolist() == [-1.75, 0.25, 0.25, 0.25, 0.25, -1.75]
    assert asked == [[3.0, 5.0]]  # only the next states no row holds, and only after Q drove
    assert frames["next", "reward"].flatten().tolist() == [0.25] * 6  # R is kept for metrics
    assert takeover_cost(frames, 0.0, next_unsafe) is frames
    assert takeover_cost(frames.exclude(("safety", "takeover")), 2.0) is not None  # no S: as is


def test_takeover_cost_reaches_what_q_learns_and_not_what_is_logged(nets, tmp_path):
    """In a stage-5 run where S takes over some states (threshold among its scores), Q learns
    from R - cost at the hand-overs; the batches (and the metrics) keep R."""
    runs = {}
    for cost in (0.0, 5.0):
        hook = Rewards()
        cfg = RLConfig(arm="random_safety", safety_threshold=0.035, takeover_cost=cost,
                       **{**TINY_RL, "frames": 40})  # fmt: skip
        rl(cfg, tmp_path / str(cost), **nets, progress=False, hooks=[hook])
        runs[cost] = hook
    plain, costly = runs[0.0], runs[5.0]
    taken = torch.cat(costly.taken)
    assert taken.any() and not taken.all()  # the test means something: both drivers drove
    assert torch.cat(plain.learnt).abs().max() <= 1.0  # R is a tanh
    assert torch.cat(costly.learnt).min() <= -4.0  # R - 5 at a hand-over
    assert torch.cat(costly.logged).abs().max() <= 1.0  # what the metrics read is R
