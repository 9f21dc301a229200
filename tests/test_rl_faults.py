"""Stage 5 through faults: a collector worker killed with SIGKILL, the learner
stopped by SIGINT or SIGTERM. Each run is a subprocess under a hard timeout: a hang fails.

The learner's children are its workers (and multiprocessing's resource tracker): the tests
find them with ``ps``, kill one, and check that none outlives the learner.
"""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from conftest import TINY_RL, random_nets, stderr_once_stopped, stopped_at

pytestmark = pytest.mark.faults  # their own CI step (.ci/run): out of the 15-minute suite

PROC_BACKENDS = ("multiprocess", "async")
FRAMES = 60
WAIT = 300  # seconds to the first checkpoint: 2 workers start in ~20 s, longer on a busy machine


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=2.0)


def _env() -> dict[str, str]:
    return {**os.environ, "SDL_VIDEODRIVER": "offscreen"}


def _cmd(out, nets, backend) -> list[str]:
    cmd = [sys.executable, "-m", "steer_torchrl", "rl", "--out", str(out), "--arm", "il_safety",
           "--policy", nets["policy"], "--reward", nets["reward"], "--safety", nets["safety"],
           "--no-progress", "--collector", backend, "--num-collectors", "2"]  # fmt: skip
    for key, value in {**TINY_RL, "frames": FRAMES}.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    return cmd


def _children(pid: int) -> dict[int, str]:
    ps = subprocess.run(["ps", "-o", "pid=,args=", "--ppid", str(pid)], capture_output=True,
                        text=True).stdout  # fmt: skip
    return {int(line.split(None, 1)[0]): line.split(None, 1)[1] for line in ps.splitlines()}


def _workers(pid: int) -> list[int]:
    return sorted(p for p, args in _children(pid).items() if "resource_tracker" not in args)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is dead, only not yet reaped
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def _as_at_a_terminal() -> None:
    # A job started in the background by a shell (``cmd &``, nohup, a CI runner) inherits
    # SIGINT ignored, and Python keeps it so: Ctrl-C cannot reach it, rightly. The learner
    # here is a foreground command's, as at a terminal: SIGINT raises KeyboardInterrupt.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_and_wait_for_checkpoint(cmd, out, workers=None):
    """The learner started, once it has a checkpoint and 2 workers (``workers(pid)``)."""
    workers = workers or _workers
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_as_at_a_terminal)  # fmt: skip
    deadline = time.monotonic() + WAIT
    while not (out / "checkpoint.pt").exists() or len(workers(proc.pid)) < 2:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no checkpoint within {WAIT} s: {proc.communicate()[1][-2000:]}")
        time.sleep(0.05)
    return proc


def _stderr_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def _stopped_at(proc, out, died: str, timeout: float) -> int:
    """The learner's one-line stop after a worker's death (``died``: the regex of how the
    line names it); the frames of the checkpoint it names, checked against the file."""
    err = stderr_once_stopped(proc, timeout, "the learner", "its worker's death")
    lines = [line for line in _stderr_lines(err) if line.startswith("steer-torchrl rl:")]
    assert (
        proc.returncode == 1
        and len(_stderr_lines(err)) == len(lines) == 1
        or ("Ray" in died and proc.returncode == 1 and len(lines) == 1)
    ), err[-3000:]  # Ray's own log lines may stand beside it; the processes print nothing else
    at = stopped_at(
        lines[0],
        rf"steer-torchrl rl: collector worker [01] {died} at (\d+) of {FRAMES} frames; saved "
        r"the run to (.+): rerun the same command to resume from it",
        out / "checkpoint.pt",
    )
    assert 10 <= at < FRAMES, lines[0]
    return at


def _resume_exactly(cmd, out, at: int) -> None:
    done = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["resumed_from"] == at and result["frames"] == FRAMES
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == list(range(FRAMES // 10))
    assert [int(r["frames"]) for r in rows] == list(range(10, FRAMES + 1, 10))


_PUSH_TO_A_DEAD_WORKER = """
import os, signal, sys, time
from functools import partial
from steer_torchrl.models import PaperCNN, make_qvalue_module
from steer_torchrl.rl import RLConfig, make_rl_env
from steer_torchrl.rl.collectors import (CollectorConfig, WorkerDied, make_collector,
                                         push_policy_weights, watch_workers)

if __name__ == "__main__":
    env_fn = partial(make_rl_env, RLConfig(), PaperCNN(head="reward"))
    policy = make_qvalue_module(PaperCNN(head="q"))
    cfg = CollectorConfig(backend=sys.argv[1], num_collectors=2)
    collector = make_collector(cfg, env_fn, policy, 4, -1, seed=0)
    next(watch_workers(collector))  # the learner has a batch; it updates Q, then pushes
    print(collector.procs[0].pid, flush=True)
    os.kill(collector.procs[0].pid, signal.SIGKILL)
    time.sleep(0.5)
    t0 = time.monotonic()
    try:
        push_policy_weights(collector)
    except WorkerDied as err:
        print(f"{err} after {time.monotonic() - t0:.1f} s")
    collector.shutdown()
"""


@pytest.mark.slow
@pytest.mark.parametrize("backend", PROC_BACKENDS)
def test_a_weight_push_to_a_dead_worker_raises_rather_than_waits_for_ever(backend, tmp_path):
    # The hang this guards against: TorchRL 0.14.1's shared-memory weight sync waits for each
    # worker's acknowledgement with no timeout; a worker killed while the learner updated
    # Q never acknowledges, and the learner sat in Queue.get() for ever.
    script = tmp_path / "push.py"
    script.write_text(textwrap.dedent(_PUSH_TO_A_DEAD_WORKER))
    done = subprocess.run([sys.executable, str(script), backend], env=_env(),
                          capture_output=True, text=True, timeout=WAIT)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    pid, said = done.stdout.split("\n", 1)
    said = re.fullmatch(rf"collector worker 0 \(pid {pid}\) died \(killed by SIGKILL\) after "
                        r"([\d.]+) s\n", said)  # fmt: skip
    assert said and float(said.group(1)) < 5, done.stdout + done.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.parametrize("backend", PROC_BACKENDS)
def test_a_killed_worker_stops_the_run_in_one_line_and_the_rerun_resumes(backend, nets, tmp_path):
    out = tmp_path / "run"
    cmd = _cmd(out, nets, backend)
    proc = _start_and_wait_for_checkpoint(cmd, out)
    workers = _workers(proc.pid)
    # Which index a pid has, only the learner knows: the order of pids is not the order of
    # the workers everywhere (CI's sandbox gave worker 0 the higher pid). The line names both.
    killed = workers[1]
    os.kill(killed, signal.SIGKILL)  # seconds to the stop on a quiet machine, 45 at worst seen
    at = _stopped_at(proc, out, rf"\(pid {killed}\) died \(killed by SIGKILL\)", 90)
    assert not any(_alive(w) for w in workers), "a worker outlived the learner"
    _resume_exactly(cmd, out, at)


@pytest.mark.slow
@pytest.mark.parametrize(
    "sig, code, name",
    [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGINT, 130, "Ctrl-C")],
    ids=["sigterm", "sigint"],
)
def test_a_signal_on_the_learner_is_one_line_no_orphan_and_a_resume(
    sig, code, name, nets, tmp_path
):
    out = tmp_path / "run"
    cmd = _cmd(out, nets, "multiprocess")
    proc = _start_and_wait_for_checkpoint(cmd, out)
    workers = _workers(proc.pid)
    if sig == signal.SIGINT:  # Ctrl-C: the terminal signals the whole process group
        for pid in (proc.pid, *workers):
            os.kill(pid, sig)
    else:
        proc.send_signal(sig)
    err = stderr_once_stopped(proc, 60, "the learner", name)
    lines = _stderr_lines(err)
    assert proc.returncode == code and len(lines) == 1, err[-3000:]  # no leaked-semaphore warning
    at = stopped_at(
        lines[0],
        rf"steer-torchrl rl: stopped by {name} at \d+ of {FRAMES} frames; the last "
        r"checkpoint, at (\d+) frames, is (.+): rerun the same command to resume from it",
        out / "checkpoint.pt",
    )
    assert not any(_alive(w) for w in workers), "a worker outlived the learner"
    _resume_exactly(cmd, out, at)


def _descendants(pid: int) -> dict[int, str]:
    """Every process under ``pid`` (a local Ray instance's actors are its raylet's children)."""
    ps = subprocess.run(["ps", "-eo", "pid=,ppid=,args="], capture_output=True, text=True).stdout
    rows = [line.split(None, 2) for line in ps.splitlines() if len(line.split(None, 2)) == 3]
    found, frontier = {}, {pid}
    while frontier:
        frontier = {int(p) for p, pp, _ in rows if int(pp) in frontier}
        found |= {int(p): a for p, _, a in rows if int(p) in frontier}
    return found


def _ray_actors(pid: int) -> list[int]:
    # Ray names an actor's process after its class (setproctitle): ray::<class>...
    return sorted(
        p for p, a in _descendants(pid).items() if a.startswith("ray::") and "Collector" in a
    )


@pytest.mark.slow
@pytest.mark.ray
def test_a_killed_ray_actor_stops_the_run_in_one_line_and_the_rerun_resumes(nets, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "run"
    cmd = _cmd(out, nets, "ray") + ["--ray-address", "local"]
    proc = _start_and_wait_for_checkpoint(cmd, out, _ray_actors)
    killed = _ray_actors(proc.pid)[0]
    os.kill(killed, signal.SIGKILL)
    at = _stopped_at(proc, out, rf"died \(Ray actor pid {killed}\b.*\)", 120)
    _resume_exactly(cmd, out, at)
