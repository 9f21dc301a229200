"""Stage 5's arms side by side: :func:`run_arms` trains several arms (or seeds), one process
each; the recipe's stage 5 runs its arms through it."""

from __future__ import annotations

from typing import Any

__all__ = ["run_arms"]


def run_arms(
    jobs: list[tuple], parallel: int = 1, progress: bool = True, logger=None
) -> list[dict[str, Any]]:
    """Run :func:`~steer_torchrl.rl.rl` on each ``(cfg, out_dir, policy, reward,
    safety[, judge])``, ``parallel`` at a time, one process each (spawned: no forked torch state), each
    progress bar on its own line. Every job resumes from its own checkpoint. ``logger``: a
    :class:`~steer_torchrl.loggers.LoggerConfig`, from which each job makes its own logger."""
    from steer_torchrl.rl import rl

    def kwargs(job: tuple) -> dict[str, Any]:  # a sixth element: the judge reward network
        return {"logger": logger} | ({"judge": job[5]} if len(job) > 5 else {})

    if parallel <= 1 or len(jobs) <= 1:
        return [rl(*job[:5], progress, **kwargs(job)) for job in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from steer_torchrl.processes import die_with_parent  # an orphaned arm must not write on

    ex = ProcessPoolExecutor(
        min(parallel, len(jobs)), mp_context=mp.get_context("spawn"), initializer=die_with_parent
    )
    try:
        futures = [
            ex.submit(_arm, *job[:5], progress, i % parallel, **kwargs(job))
            for i, job in enumerate(jobs)
        ]
        return [f.result() for f in futures]
    except KeyboardInterrupt:
        # Ctrl-C reaches the arms too (the terminal signals the whole group), SIGTERM only this
        # process: a plain shutdown would wait for every running arm to train out its budget.
        # Stop them too, by SIGTERM, which each arm takes as this process does (_arm): it stops
        # at its last checkpoint, the rerun resumes from it, and the pool's processes exit
        # cleanly. (ProcessPoolExecutor has no public handle on its processes.)
        for proc in list(ex._processes.values()):
            if proc.is_alive():
                proc.terminate()
        raise
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _arm(*args, **kwargs) -> dict[str, Any]:
    """One arm in a pool's process: :func:`~steer_torchrl.rl.rl`, SIGTERM unwinding it as
    Ctrl-C does (the CLI's handling, :func:`~steer_torchrl.errors.sigterm_as_interrupt`)."""
    from steer_torchrl.errors import sigterm_as_interrupt
    from steer_torchrl.rl import rl

    with sigterm_as_interrupt():
        return rl(*args, **kwargs)
