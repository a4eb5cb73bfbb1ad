"""Where a run's figures are drawn and its ``mil`` recording written: in the run's own process, or in warm
helper processes started with the run.

A ``mil`` run is one process on one core: the figures (about 2.8 s for eccentric-load's six, serially)
and the Rerun recording (about 0.5 s) come after it, and the imports they need (matplotlib 0.65 s, Rerun
0.9 s) before them. :class:`PoolRenderer` starts ``workers`` processes when the run starts (``python -m
bench.render_pool``: a clean interpreter, nothing inherited) that import those libraries on the other core
while the run goes on; at the end the figures go to them in two balanced groups and the recording as a
third job (pickled over the worker's stdin, the answer over its stdout), each to the first idle worker. The
run's process never imports matplotlib or Rerun then.

What a worker writes is the same bytes the run's process would write (the same code, the same
matplotlib): :class:`InProcessRenderer` is the other implementation of the one :class:`Renderer`
protocol, and the fallback: a worker that dies (a crash, a kill) or a pool that cannot start costs the
speed, not the figures. Workers ignore SIGINT (the run's Ctrl-C is the run's), and exit when their stdin
closes: at :meth:`PoolRenderer.close`, or when the run's process ends however it ends (a SIGKILLed run
leaves none behind).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING

from bench.rendering import Renderer

if TYPE_CHECKING:
    from bench.config import BenchConfig
    from bench.trace import Trace

FIGURE_GROUPS: tuple[tuple[str, ...], ...] = (
    ("pose", "currents", "virtual_inputs"),
    ("gaps", "lift_landing", "forces", "travel"),
)
"""The figures split in two groups of about equal drawing time (eccentric-load at mil, one core: pose 0.63 s,
currents 0.50, virtual inputs 0.31 against gaps 0.55, lift and landing 0.43, forces 0.38; travel, when the
tray travels, about 0.4)."""


def _draw(trace: Trace, out_dir: Path, title: str, events: Sequence[tuple[float, str]],
          controller_kind: str | None, only: Sequence[str] | None) -> list[Path]:
    from bench.figures import write_figures

    return write_figures(trace, out_dir, title=title, events=events, controller_kind=controller_kind, only=only)


def _record(path: Path, cfg: BenchConfig, trace: Trace, events: Sequence[tuple[float, str]],
            recording_id: str) -> dict[str, int]:
    from bench.recorder import write_trace_recording
    from bench.telemetry_schema import trace_batches

    return write_trace_recording(path, cfg, trace_batches(trace), events, recording_id=recording_id)


class InProcessRenderer:
    """Everything in the run's own process, one after the other."""

    concurrent = False

    def figures(self, trace: Trace, out_dir: Path, *, title: str, events: Sequence[tuple[float, str]],
                controller_kind: str | None) -> list[Path]:
        return _draw(trace, out_dir, title, events, controller_kind, None)

    def recording(self, path: Path, cfg: BenchConfig, trace: Trace, events: Sequence[tuple[float, str]],
                  recording_id: str) -> dict[str, int]:
        return _record(path, cfg, trace, events, recording_id)

    def close(self) -> None:
        pass


def _warm() -> None:
    """A worker's start: the libraries its jobs need, imported now, and matplotlib's one-off costs paid (the
    font cache, the text and PNG paths of a first figure: about 0.4 s)."""
    import io

    import bench.figures
    import bench.recorder
    import bench.telemetry_schema

    fig, _, axes = bench.figures.new_time_figure(2, title="warm-up")
    axes[0].plot([0.0, 1.0], [0.0, 1.0])
    axes[1].set_ylabel("[µm]")
    bench.figures.freeze_layout(fig)
    fig.savefig(io.BytesIO(), format="png", **bench.figures.SAVE_OPTIONS)


JOBS: dict[str, Callable[..., object]] = {"figures": _draw, "recording": _record}
"""What a worker does, by name (a job is ``(name, args)``, pickled on its stdin; its answer ``("ok", value)``
or ``("error", exception)`` on its stdout)."""


def worker_main() -> int:
    """``python -m bench.render_pool``: a render worker. It reads jobs until its stdin closes (the run's
    process closed it, or ended: a killed run's workers end with it) and ignores SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    jobs_in, answers = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr          # (anything a library prints goes to the log, not into the answers)
    _warm()
    while True:
        try:
            name, args = pickle.load(jobs_in)
        except EOFError:
            # (every answer is flushed, every file a job wrote closed: nothing is left for the interpreter's
            # tear-down of matplotlib and Rerun, which takes longer than the job)
            os._exit(0)
        try:
            answer: tuple[str, object] = ("ok", JOBS[name](*args))
        except Exception as exc:             # (the run's process raises it: OSError, ValueError, ...)
            answer = ("error", exc)
        try:
            pickle.dump(answer, answers, protocol=pickle.HIGHEST_PROTOCOL)
            answers.flush()
        except (BrokenPipeError, OSError):
            return 0


class WorkerDied(RuntimeError):
    """A render worker ended before it answered (the message says how)."""


class _Worker:
    """One ``python -m bench.render_pool`` child and its job pipe (one job at a time)."""

    def __init__(self, log: IO[bytes] | int) -> None:
        from drivers.hub import python_argv  # (-P: a bench/ folder where the user works cannot shadow ours)

        self.proc = subprocess.Popen(python_argv("-m", "bench.render_pool"), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=log)

    def call(self, name: str, *args: object) -> object:
        proc = self.proc
        assert proc.stdin is not None and proc.stdout is not None
        try:
            pickle.dump((name, args), proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            proc.stdin.flush()
            kind, value = pickle.load(proc.stdout)
        except (EOFError, OSError, pickle.UnpicklingError) as exc:
            code = proc.poll()
            raise WorkerDied(f"render worker (pid {proc.pid}) ended"
                             f"{f' with code {code}' if code is not None else ''} before it answered: "
                             f"{type(exc).__name__}: {exc}") from None
        if kind == "error":
            assert isinstance(value, BaseException)
            raise value
        return value

    def end_jobs(self) -> None:
        """Close the job pipe: the worker exits."""
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()

    def close(self, timeout_s: float = 10.0) -> None:
        proc = self.proc
        self.end_jobs()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


class PoolRenderer:
    """``workers`` warm processes (started now, importing while the run goes on); each job goes to the first
    idle one, and falls back to the run's own process if its worker died (see the module docstring)."""

    concurrent = True

    def __init__(self, workers: int = 2, log: IO[bytes] | int = subprocess.DEVNULL) -> None:
        if workers < 1:
            raise ValueError(f"a render pool needs at least one worker, got {workers}")
        self.fell_back: list[str] = []          # why each job that fell back did (its worker's end)
        self._workers = [_Worker(log) for _ in range(workers)]
        self._idle: queue.Queue[_Worker] = queue.Queue()
        for worker in self._workers:
            self._idle.put(worker)
        self._closed = False

    @property
    def pids(self) -> list[int]:
        return [w.proc.pid for w in self._workers]

    def _run(self, name: str, args: tuple[object, ...], fallback: Callable[[], object]) -> object:
        worker = self._idle.get()
        try:
            if worker.proc.poll() is None:
                return worker.call(name, *args)
            self.fell_back.append(f"render worker (pid {worker.proc.pid}) had ended with code "
                                  f"{worker.proc.returncode}")
        except WorkerDied as exc:
            self.fell_back.append(str(exc))
        finally:
            self._idle.put(worker)
        return fallback()

    def figures(self, trace: Trace, out_dir: Path, *, title: str, events: Sequence[tuple[float, str]],
                controller_kind: str | None) -> list[Path]:
        results: list[list[Path]] = [[] for _ in FIGURE_GROUPS]

        def group(i: int) -> Callable[[], None]:
            names = FIGURE_GROUPS[i]

            def job() -> None:
                paths = self._run("figures", (trace, out_dir, title, list(events), controller_kind, names),
                                  lambda: _draw(trace, out_dir, title, events, controller_kind, names))
                assert isinstance(paths, list)
                results[i] = paths
            return job

        run_jobs(self, [group(i) for i in range(len(FIGURE_GROUPS))])
        return [p for r in results for p in r]

    def recording(self, path: Path, cfg: BenchConfig, trace: Trace, events: Sequence[tuple[float, str]],
                  recording_id: str) -> dict[str, int]:
        out = self._run("recording", (path, cfg, trace, list(events), recording_id),
                        lambda: _record(path, cfg, trace, events, recording_id))
        assert isinstance(out, dict)
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for worker in self._workers:
            worker.end_jobs()          # (all at once: they exit together)
        for worker in self._workers:
            worker.close()


def auto_render_workers(cpus: int | None = None, load: float | None = None) -> int:
    """``--render-workers auto``: two workers when this machine has a core the run does not need and nothing
    else is using it (``cpus`` >= 2 and the 1-minute load average ``load`` <= cpus - 0.5: a run of its
    own, or the previous one a moment ago, counts about 1), else none. The workers' imports and warm-up cost
    about 2.5 s of CPU; on an idle core they hide behind the run, on a busy machine they would slow the run
    itself (the figures are the same bytes either way)."""
    cpus = (os.cpu_count() or 1) if cpus is None else cpus
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = float(cpus)
    return 2 if cpus >= 2 and load <= cpus - 0.5 else 0


def make_renderer(workers: int) -> Renderer:
    """A :class:`PoolRenderer` of ``workers`` processes, or (0, or a pool that cannot start) the run's own
    process."""
    if workers <= 0:
        return InProcessRenderer()
    try:
        return PoolRenderer(workers)
    except OSError:           # (no processes to be had: the run still draws its figures)
        return InProcessRenderer()


def run_jobs(renderer: Renderer, jobs: Sequence[Callable[[], object]]) -> None:
    """Run ``jobs`` (each hands its work to ``renderer``): at the same time, from threads of this process,
    when the renderer's work runs elsewhere, else one after the other; returns when all are done."""
    if len(jobs) <= 1 or not renderer.concurrent:
        for job in jobs:
            job()
        return
    errors: list[BaseException] = []

    def guarded(job: Callable[[], object]) -> None:
        try:
            job()
        except BaseException as exc:    # (re-raised below, in this thread)
            errors.append(exc)

    threads = [threading.Thread(target=guarded, args=(job,), name=f"render-{i}", daemon=True)
               for i, job in enumerate(jobs)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if errors:
        raise errors[0]


__all__ = [
    "FIGURE_GROUPS",
    "InProcessRenderer",
    "PoolRenderer",
    "Renderer",
    "WorkerDied",
    "auto_render_workers",
    "make_renderer",
    "run_jobs",
]


if __name__ == "__main__":
    sys.exit(worker_main())
