"""Stage 5's collector on a real two-node Ray cluster on this machine.

A keeper process holds a ``ray.cluster_utils.Cluster``: a head node (1 CPU, resource
``head_node``) and a second node (2 CPUs, resource ``collector_node``), each its own GCS /
raylet processes, in a private temp dir under /tmp (Unix socket paths must stay short), so
that neither another job's Ray nor ``/tmp/ray`` is touched. (``ray stop`` is not used: it stops
every Ray on the machine, other jobs' too.) The keeper shuts the cluster down when the fixture
closes its stdin, also on a failure; one that does not exit within 90 s has its process group
(a session of its own, its nodes' processes started in it) killed.

The learner runs ``steer-torchrl rl`` as a user would, joining the cluster by address, with
``--ray-worker-resources '{"collector_node": 1}'``. Every phase is a subprocess under a hard
timeout: a hang fails. Marked ``cluster``: the default suite leaves these out (pyproject's
addopts); CI runs them in a step of their own (``python -m pytest -q -m cluster``).
"""

import csv
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
from conftest import TINY_RL, random_nets, stopped_at

pytestmark = pytest.mark.cluster
ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 30
START = 240  # seconds for the cluster to come up (33 s seen at a load of 4 on 2 cores)
RUN = 400  # seconds for one stage-5 run of FRAMES frames

_KEEPER = """
import json, os, sys, time
from ray.cluster_utils import Cluster

cluster = Cluster(initialize_head=True, head_node_args={
    "num_cpus": 1, "resources": {"head_node": 1}, "include_dashboard": False,
    "temp_dir": sys.argv[1]})  # the second node shares the head's session dir
try:
    node = cluster.add_node(num_cpus=2, resources={"collector_node": 2})
    cluster.wait_for_nodes()
    print(json.dumps({"address": cluster.address, "head": cluster.head_node.node_id,
                      "collector_node": node.node_id}), flush=True)
    for line in sys.stdin:  # commands, one a line, until the test closes stdin
        if line.strip() == "kill collector_node":  # SIGKILL its raylet and the rest
            cluster.remove_node(node, allow_graceful=False)
            print(json.dumps({"killed": node.node_id}), flush=True)
        elif line.strip() == "add collector_node":  # a new machine in the lost one's place
            node = cluster.add_node(num_cpus=2, resources={"collector_node": 2})
            cluster.wait_for_nodes()
            print(json.dumps({"collector_node": node.node_id}), flush=True)
finally:
    cluster.shutdown()
"""

# Run in a driver of its own, after (or while) the learner runs: the GCS keeps the actor table,
# dead actors too, with the node each ran on.
_ACTORS = """
import json, sys, ray
ray.init(address=sys.argv[1], log_to_driver=False, logging_level="ERROR")
actors = ray._private.state.actors()
print(json.dumps([{"cls": a["ActorClassName"], "node": a["Address"]["NodeID"],
                   "state": a["State"]} for a in actors.values()]))
ray.shutdown()
"""

# The policy is Q with a zeroed head, so its action_value is the head's bias whatever the
# screen (as in test_collectors.py): a batch shows which weights the actor drove with.
_PUSH = """
import json, sys
from functools import partial
import ray, torch
from steer_torchrl.models import PaperCNN, make_qvalue_module
from steer_torchrl.rl import RLConfig, make_rl_env
from steer_torchrl.rl.collectors import CollectorConfig, make_collector, push_policy_weights

def set_q(q, bias):
    with torch.no_grad():
        q.head.weight.zero_()
        q.head.bias.copy_(torch.tensor(bias))

torch.manual_seed(0)
env_fn = partial(make_rl_env, RLConfig(), PaperCNN(head="reward"))
q = PaperCNN(head="q")
set_q(q, [1.0, 2.0, 3.0])
cfg = CollectorConfig(backend="ray", num_collectors=1, ray_address=sys.argv[1],
                      ray_worker_resources={"collector_node": 1},
                      ray_init={"log_to_driver": False})
collector = make_collector(cfg, env_fn, make_qvalue_module(q), 4, 16, seed=11)
(actor,) = collector.remote_collectors
node = ray.get(actor.__ray_call__.remote(lambda self: ray.get_runtime_context().get_node_id()))
values = []
try:
    for i, batch in enumerate(collector):
        values.append(sorted({tuple(v) for v in batch["action_value"].tolist()}))
        if i == 0:
            set_q(q, [3.0, 2.0, 1.0])
            push_policy_weights(collector)
finally:
    collector.shutdown()
print(json.dumps({"node": node, "values": values}))
"""


def _env() -> dict[str, str]:
    # The keeper's env is its nodes' (and so the actors'): they import steer_torchrl from here.
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    path = [str(ROOT), *filter(None, env.get("PYTHONPATH", "").split(os.pathsep))]
    return {**env, "SDL_VIDEODRIVER": "offscreen", "PYTHONPATH": os.pathsep.join(path)}


class _Keeper:
    def __init__(self) -> None:
        self.temp = tempfile.mkdtemp(prefix="rc", dir="/tmp")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(_KEEPER), self.temp], env=_env(),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip
        self.info = self.read(START)

    def read(self, timeout: float) -> dict:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            try:
                code = self.proc.wait(timeout=1)
            except subprocess.TimeoutExpired:
                code = None
            raise TimeoutError(
                f"the cluster's keeper said nothing within {timeout} s"
                if code is None
                else f"the cluster's keeper exited {code} (its stderr is above)"
            )
        return json.loads(line)

    def kill_collector_node(self) -> dict:
        return self._say("kill collector_node", 60)

    def add_collector_node(self) -> dict:
        return self._say("add collector_node", START)

    def _say(self, command: str, timeout: float) -> dict:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self.read(timeout)

    def close(self) -> None:
        try:
            self.proc.stdin.close()  # the keeper's cluster.shutdown()
            self.proc.wait(timeout=90)
        except (subprocess.TimeoutExpired, OSError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # its nodes are in its process group
            self.proc.wait(timeout=30)
        shutil.rmtree(self.temp, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster():
    keeper = None
    try:
        keeper = _Keeper()
        yield keeper
    finally:
        if keeper is not None:
            keeper.close()


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=2.0)


def _cmd(out, nets, *collector: str) -> list[str]:
    cmd = [sys.executable, "-m", "steer_torchrl", "rl", "--out", str(out), "--arm", "il_safety",
           "--policy", nets["policy"], "--reward", nets["reward"], "--safety", nets["safety"],
           "--no-progress", "--collector", "ray", "--num-collectors", "1", *collector]  # fmt: skip
    for key, value in {**TINY_RL, "frames": FRAMES}.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    return cmd


def _run(cmd, timeout=RUN) -> dict:
    done = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def _rows(path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _actors(address) -> list[dict]:
    done = subprocess.run([sys.executable, "-c", _ACTORS, address], env=_env(),
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def _collectors(address) -> list[dict]:
    return [a for a in _actors(address) if "Collector" in a["cls"]]


#: metrics.csv columns that are the clock's (the rest depend only on the seed, the frames and
#: the weights the actor drove with).
CLOCK = ("seconds_per_frame",)


def test_stage_5_runs_its_actor_on_the_collector_node_and_matches_a_local_ray(
    cluster, nets, tmp_path
):
    address = cluster.info["address"]
    before = {a["node"] for a in _collectors(address)}
    assert not before, "collector actors on the cluster before the run"
    t0 = time.monotonic()
    res = _run(_cmd(tmp_path / "cluster", nets, "--ray-address", address,
                    "--ray-worker-resources", '{"collector_node": 1}'))  # fmt: skip
    cluster_s = time.monotonic() - t0
    # (a) the actor ran on the second node: the GCS's actor table names its node
    placed = _collectors(address)
    assert len(placed) == 1, placed
    assert placed[0]["node"] == cluster.info["collector_node"] != cluster.info["head"]
    # (c) frames and epochs as configured, and as a local Ray instance's run at the same seed
    rows = _rows(tmp_path / "cluster" / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == list(range(FRAMES // 10))
    assert [int(r["frames"]) for r in rows] == list(range(10, FRAMES + 1, 10))
    assert res["frames"] == FRAMES and res["updates"] > 0
    local = _run(_cmd(tmp_path / "local", nets, "--ray-address", "local"))
    local_rows = _rows(tmp_path / "local" / "metrics.csv")
    shared = [c for c in rows[0] if c not in CLOCK]
    assert {"epoch", "frames", "avg_reward", "takeover_fraction", "td_loss"} <= set(shared)
    # Compared exactly (tolerance 0): with one actor, TorchRL's async Ray iterator asks for
    # batch k+1 only after the learner's update and push on batch k, so where the actor runs
    # changes nothing it computes. (With 2 actors which one's batch comes first is the
    # clock's, and the rows would differ.)
    assert [{c: r[c] for c in shared} for r in rows] == [
        {c: r[c] for c in shared} for r in local_rows
    ]
    assert {k: res[k] for k in ("frames", "updates", "takeover_fraction")} == {
        k: local[k] for k in ("frames", "updates", "takeover_fraction")
    }
    print(f"cluster run {cluster_s:.0f} s")


def test_pushed_weights_reach_the_actor_on_the_collector_node(cluster, tmp_path):
    # (b) after one push, the actor on the second node acts with the learner's new weights:
    # async Ray asks for the next batch after the push, so batch 1 on is NEW, batch 0 OLD.
    script = tmp_path / "push.py"
    script.write_text(textwrap.dedent(_PUSH))
    done = subprocess.run([sys.executable, str(script), cluster.info["address"]], env=_env(),
                          capture_output=True, text=True, timeout=RUN)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    said = json.loads(done.stdout.strip().splitlines()[-1])
    assert said["node"] == cluster.info["collector_node"]
    old, new = [[1.0, 2.0, 3.0]], [[3.0, 2.0, 1.0]]
    assert said["values"] == [old, new, new, new], said


def test_losing_the_collector_node_stops_the_run_in_one_line_and_resumes_on_a_new_one(
    cluster, nets, tmp_path
):
    # Last in the module: it replaces the second node.
    out = tmp_path / "run"
    cmd = _cmd(out, nets, "--ray-address", cluster.info["address"],
               "--ray-worker-resources", '{"collector_node": 1}')  # fmt: skip
    i = cmd.index("--frames")
    cmd[i + 1] = str(FRAMES * 20)  # long enough to be killed mid-run
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + RUN
        while not (out / "checkpoint.pt").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                pytest.fail(f"no checkpoint within {RUN} s: {proc.communicate()[1][-2000:]}")
            time.sleep(0.2)
        cluster.kill_collector_node()
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    lines = [line for line in err.splitlines() if line.startswith("steer-torchrl rl:")]
    assert proc.returncode == 1 and len(lines) == 1, err[-3000:]
    at = stopped_at(
        lines[0],
        rf"steer-torchrl rl: collector worker 0 died \(.+\) at (\d+) of {FRAMES * 20} "
        r"frames; saved the run to (.+): rerun the same command to resume from it",
        out / "checkpoint.pt",
    )
    assert 10 <= at < FRAMES * 20, lines[0]
    # While no node has collector_node, the same command would wait (Ray queues an actor it
    # cannot place). With a new node in the lost one's place, it resumes from the checkpoint
    # and ends the run: every epoch once, in order, none lost or counted twice.
    new = cluster.add_collector_node()["collector_node"]
    res = _run(cmd)
    assert res["resumed_from"] == at and res["frames"] == FRAMES * 20
    rows = _rows(out / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == list(range(FRAMES * 2))
    assert [int(r["frames"]) for r in rows] == list(range(10, FRAMES * 20 + 1, 10))
    assert any(a["node"] == new for a in _collectors(cluster.info["address"]))  # it ran there
