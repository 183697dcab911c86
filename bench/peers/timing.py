"""Timing the rows: a batch split over threads, the host paced to finished device steps, repeats interleaved
row by row, and SIGTERM turned into "stop after this step"."""

import signal
import statistics
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext

import numpy as np
import warp as wp

from bench.peers import engines
from bench.peers.engines import NewtonSetup
from bench.peers.problem import Problem, batch_metrics, shortfall, verdict
from clothsim.config import SimConfig


class StepPacer:
    """Keeps the host at most one control step ahead of a CUDA device, so a time limit checked on the host measures
    finished work: a captured step is queued in microseconds, and without this a row's whole episode would be queued
    before the first check. The step before the latest one is waited for, so the device is never idle on the host.
    Once a step takes `serial_after_s` or more, the step just queued is waited for instead: nothing is left queued
    when the host looks, so a limit or SIGTERM is acted on as the running step ends, not one step later, at a cost
    of the host's turnaround between steps (~0.1 ms against >= 1 s). On the CPU launches are synchronous and this
    does nothing. Every timed repeat is paced (SIGTERM and the progress lines need finished steps too)."""

    def __init__(self, device, serial_after_s: float = 1.0, clock=time.perf_counter):
        self.cuda = wp.get_device(device).is_cuda
        self.device, self.serial_after_s, self.clock = device, serial_after_s, clock
        self.previous: wp.Event | None = None
        self.serial = False
        self.finished_at = clock()  # made as the first step is queued

    @property
    def lag(self) -> int:
        """Steps queued that may not have finished when `stepped` returns (0 or 1)."""
        return int(self.previous is not None)

    def _finished(self) -> None:
        now = self.clock()
        self.serial |= now - self.finished_at >= self.serial_after_s  # one step's time: the device never idled
        self.finished_at = now

    def stepped(self) -> None:
        """Call after queueing a step: returns once every step before it (every step, once they are slow) has
        finished."""
        if not self.cuda:
            return
        event = wp.get_stream(self.device).record_event(wp.Event(self.device))
        if self.previous is not None:
            wp.synchronize_event(self.previous)
            self._finished()
        if self.serial:  # (it may have become so just above, from the step before this one)
            wp.synchronize_event(event)
            self._finished()
        self.previous = None if self.serial else event


class StepLog:
    """A timed repeat's progress for `Row.time_episodes(on_step=...)`: at most one line every `every_s` seconds
    with the steps finished, env-steps/s and seconds a step so far (a slow row's rate reads 0.04 at two decimals)
    and the time left (a Style3D row at CPU batch 8 takes ~100 s a step, an hour a repeat)."""

    def __init__(self, label: str, steps: int, batch: int, log=print, every_s: float = 60.0):
        self.label, self.steps, self.batch, self.log, self.every_s = label, steps, batch, log, every_s
        self.last = 0.0

    def __call__(self, done: int, seconds: float) -> None:
        if done == 0 or seconds - self.last < self.every_s:
            return
        self.last = seconds
        eta = seconds / done * (self.steps - done)
        self.log(f"    {self.label}: step {done}/{self.steps}, {done * self.batch / seconds:,.2f} env-steps/s, "
                 f"{seconds / done:.2f} s a step, {eta / 60:.1f} min left")


class Row:
    """One engine configuration at one batch: the batch split over `threads` runs stepping in parallel."""

    def __init__(self, make, problem: Problem, threads: int, record: int):
        timer = time.perf_counter()
        parts = np.array_split(np.arange(problem.batch), threads)
        # the quality episodes are the batch's first `record`, whichever parts hold them
        self.runs = [make(rows, int(np.clip(record - rows[0], 0, len(rows)))) for rows in parts]
        self.setup_seconds = time.perf_counter() - timer
        self.problem, self.times, self.rates, self.steps_done = problem, [], [], []
        self.measured: dict | None = None  # result() of the repeats so far (its metrics take ~1.6 s: 3 episodes)
        for run, rows in zip(self.runs, parts, strict=True):
            run.recorder_rows = len(rows)  # cloths this run steps
        self.pool = ThreadPoolExecutor(threads) if threads > 1 else None
        self.label = self.runs[0].label
        self.threads = threads

    def time_episodes(self, steps: int, limit_s: float | None = None, stop: "StopOnTerm | None" = None,
                      on_step=None) -> float:
        """Reset, then time `steps` control steps of every run; a run past `limit_s`, or once SIGTERM is requested
        (`stop`, deferred for the timing), stops after its current step (the rate counts the steps done, the
        metrics cover the recorded ones); `on_step(steps done, seconds)` after each finished step of the first run
        (a `StepLog`). Returns env-steps/s."""

        def go(run) -> int:
            paced = limit_s is not None or stop is not None or on_step is not None
            pacer = StepPacer(run.device) if paced else None
            for t in range(steps):
                run.step(t)
                if pacer is not None and t + 1 < steps:
                    pacer.stepped()  # the clock then counts finished steps (a GPU's queue hides them otherwise)
                    if on_step is not None and run is self.runs[0]:  # finished steps: the CPU's launches block
                        on_step(t + 1 - pacer.lag, time.perf_counter() - start)
                    late = limit_s is not None and time.perf_counter() - start > limit_s
                    if late or (stop is not None and stop.requested.is_set()):
                        wp.synchronize_device(run.device)
                        return t + 1
            wp.synchronize_device(run.device)
            return steps

        with stop.deferred() if stop is not None else nullcontext():
            for run in self.runs:
                run.reset()
            for run in self.runs:
                wp.synchronize_device(run.device)
            start = time.perf_counter()
            done = [go(self.runs[0])] if self.pool is None else list(self.pool.map(go, self.runs))
        seconds = time.perf_counter() - start
        env_steps = sum(d * run.recorder_rows for d, run in zip(done, self.runs, strict=True))
        self.times.append(seconds)
        self.rates.append(env_steps / seconds)
        self.steps_done.append(done[0])
        return env_steps / seconds

    def result(self) -> dict:
        """Rates and quality of the repeats so far (computed once per repeat: progress reports ask after each)."""
        if self.measured is not None and self.measured["repeats"] == len(self.times):
            return self.measured
        steps = min(self.steps_done)
        frames = np.concatenate([run.frames() for run in self.runs if run.recorder.shape[1]])[:, : steps + 1]
        metrics = batch_metrics(frames, self.problem)
        out = {"engine": self.label, "batch": self.problem.batch, "threads": self.threads, "steps": steps,
               "episode_steps": self.problem.steps, "repeats": len(self.times),
               "env_steps_per_s": statistics.median(self.rates), "best_env_steps_per_s": max(self.rates),
               "setup_seconds": self.setup_seconds, **metrics}
        out["verdict"] = verdict(metrics, self.problem.config) or "valid"
        out["shortfall"] = shortfall(metrics, self.problem.config)
        if hasattr(self.runs[0], "build_seconds"):
            out["build_seconds"] = sum(r.build_seconds for r in self.runs)
            out["solver_seconds"] = sum(r.solver_seconds for r in self.runs)
        self.measured = out
        return out

    def untimed(self) -> dict:
        """What a row built but not yet timed reports (the run may end before its first repeat)."""
        return {"engine": self.label, "batch": self.problem.batch,
                "verdict": f"built in {self.setup_seconds:.1f} s, not timed yet"}

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()



class Terminated(BaseException):
    """SIGTERM outside a timed repeat (a BaseException, so a build's `except Exception` lets it through)."""


class StopOnTerm:
    """What SIGTERM (`timeout`'s signal at a call's limit) does to a run: during a timed repeat or a write it asks
    the repeat to stop after its current step, as `--max-row-s` does, so the row is written with the steps it did
    and nothing starts after it; at any other time (a build: minutes at 4,096 worlds) it raises `Terminated` at
    once, the rows before it already written."""

    def __init__(self):
        self.requested = threading.Event()
        self.deferring = 0

    @contextmanager
    def deferred(self):
        self.deferring += 1
        try:
            yield
        finally:
            self.deferring -= 1

    def handle(self, signum, frame) -> None:
        self.requested.set()
        if not self.deferring:
            raise Terminated


def until_sigterm(work, in_build: str, in_step: str) -> int | None:
    """`work(stop)` with SIGTERM handled by a `StopOnTerm` (the handler put back after): None if it ran through,
    else 143 with one line on stderr, `in_build` where SIGTERM cut a build, `in_step` where it ended a timed repeat
    after its step."""
    stop = StopOnTerm()
    previous = signal.signal(signal.SIGTERM, stop.handle)
    try:
        work(stop)
    except Terminated:
        print(f"stopped by SIGTERM {in_build}", file=sys.stderr)
        return 143
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stop.requested.is_set():
        print(f"stopped by SIGTERM: {in_step}", file=sys.stderr)
        return 143
    return None



def run_rows(batch: int, setups: list[NewtonSetup], device: str, threads: int, repeats: int, record: int,
             steps: int | None = None, budget_s: float | None = None, clock: float | None = None,
             config: SimConfig = SimConfig(), row_budget_s: float | None = None, max_row_s: float | None = None,
             log=print, on_progress=None, stop: StopOnTerm | None = None) -> list[dict]:
    """clothsim and each Newton setup at one batch. Each row is timed once as soon as it is built, before the next
    is built, so a build that runs past the call's limit (a many-substep graph of thousands of worlds takes minutes)
    costs no row before it its rate; the later repeats are interleaved: each times every row once (a row whose
    timings already add up to `row_budget_s` is not repeated; nothing starts after `budget_s` since `clock`; a repeat
    stops after `max_row_s`, with the steps it did). `on_progress(results so far)` is called after every build and
    every timed repeat, so a caller can write what a killed run had measured (on a fresh GPU machine the builds
    compile Newton's kernels: minutes); once `stop` is requested no row is built or timed after the current one."""
    problem = Problem.scripted(batch, config=config)
    steps = problem.steps if steps is None else steps
    clock = time.perf_counter() if clock is None else clock
    makers = [("clothsim", lambda rows, rec: engines.ClothsimRun(problem, rows, device, rec))]
    makers += [(s.label, lambda rows, rec, s=s: engines.NewtonRun(problem, rows, device, rec, s)) for s in setups]
    rows, results = [], []
    deferred = stop.deferred if stop is not None else nullcontext

    def stopped() -> bool:
        return stop is not None and stop.requested.is_set()

    def progress() -> None:
        if on_progress is not None:
            with deferred():
                on_progress(results + [row.result() if row.times else row.untimed() for row in rows])

    def time_repeat(row: Row, r: int) -> None:
        rate = row.time_episodes(steps, max_row_s, stop, StepLog(row.label, steps, row.problem.batch, log))
        log(f"  repeat {r + 1}/{repeats} {row.label}: {rate:,.2f} env-steps/s over {row.steps_done[-1]} steps"
            + (" (stopped: SIGTERM)" if stopped() else ""))
        progress()

    for label, make in makers:
        if stopped():
            break
        if budget_s is not None and time.perf_counter() - clock > budget_s:
            results.append({"engine": label, "batch": batch, "verdict": "not run: time budget spent"})
            continue
        try:
            rows.append(Row(make, problem, threads, record))
            log(f"  built {label} at batch {batch} in {rows[-1].setup_seconds:.1f} s")
        except Exception as exc:  # a configuration Newton refuses (or runs out of memory) is reported, not fatal
            results.append({"engine": label, "batch": batch, "verdict": f"failed: {type(exc).__name__}: {exc}"[:200]})
            log(f"  {label}: {results[-1]['verdict']}")
            progress()
            continue
        progress()
        if repeats > 0 and not stopped():
            time_repeat(rows[-1], 0)
    for r in range(1, repeats):
        for row in rows:
            if stopped():
                break
            if budget_s is not None and time.perf_counter() - clock > budget_s:
                continue
            if row_budget_s is not None and sum(row.times) > row_budget_s:
                continue
            time_repeat(row, r)
    for row in rows:
        results.append(row.result())
        row.close()
    return results

