"""A run's figures drawn in worker processes, beside the tail of the run (``maglev-bench run``).

:class:`FigureWorkers` starts its processes (``python -m bench.figure_workers``) when the run starts, so
each imports matplotlib and :mod:`bench.figures` while the loop runs (the run's process imports neither)
and then waits for its job on stdin, as the bench's other processes wait for their go
(:mod:`bench.startup`); end of input (the run needed no figures, gave up or died) ends a worker before it
has done anything. :meth:`FigureWorkers.draw` hands them the run's figures once its ``trace.npz`` is
written, and the run writes its Rerun recording meanwhile; :meth:`Drawing.write` waits for them and puts
the PNGs in a directory. The workers draw with :func:`bench.figures.build_figures` from the trace the run
wrote, which is the trace the run holds, so the pixels are those :func:`bench.figures.write_figures` draws
in the run's process (tested). A disk that refuses a PNG is an OSError, as in the run's process; a trace
file that is not the run's (its rows differ: a failed rewrite) or a worker that failed otherwise is not
an error: the figures are then drawn in the run's process, as without workers. Ctrl-C is the run's (it
lands the tray, then the figures are drawn): the workers ignore it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.trace import Trace

__all__ = ["Drawing", "FigureWorkers", "StaleTrace", "default_workers", "load_trace"]

MAX_WORKERS = 3
"""More processes than this gain little: a run has five to seven figures of unequal cost."""
EXIT_STALE, EXIT_OS_ERROR = 3, 4


class StaleTrace(ValueError):
    """The trace file does not hold the run's rows (the figures are then drawn from the run's own trace)."""


def default_workers() -> int:
    """One worker per CPU this process may run on, up to :data:`MAX_WORKERS`."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:          # (not Linux)
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_WORKERS, cpus))


def load_trace(path: Path) -> Trace:
    """The trace of a run's ``trace.npz`` (its filled rows: those with a finite time)."""
    import numpy as np

    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "length"}
    return Trace(**arrays, length=int(np.isfinite(arrays["t"]).sum()))


def draw_part(trace_path: str, rows: int, part: int, parts: int, out_dir: str, title: str,
              events: Sequence[tuple[float, str]], controller_kind: str | None) -> list[tuple[int, str]]:
    """Draw every ``parts``-th of :data:`bench.figures.FIGURE_NAMES` from the ``part``-th (those of them
    the run has) from the trace at ``trace_path``, which must hold ``rows`` rows (StaleTrace otherwise);
    (index in FIGURE_NAMES, path) of each figure written."""
    from bench.figures import FIGURE_NAMES, SAVE_OPTIONS, build_figures

    trace = load_trace(Path(trace_path))
    if trace.length != rows:
        raise StaleTrace(f"{trace_path} holds {trace.length} rows, the run {rows}")
    written = []
    for name, fig in build_figures(trace, title=title, events=[(float(t), str(e)) for t, e in events],
                                   controller_kind=controller_kind, only=FIGURE_NAMES[part::parts]):
        path = Path(out_dir) / f"{name}.png"
        fig.savefig(path, **SAVE_OPTIONS)
        fig.clear()
        written.append((FIGURE_NAMES.index(name), str(path)))
    return written


def main() -> int:
    """A worker: import, wait for one job (a JSON line of :func:`draw_part`'s arguments), draw it, print
    what it wrote (a JSON line). Exit 0 done (or end of input: nothing to do), 3 stale trace, 4 OSError
    (its errno, text and file on stdout), 1 anything else."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import bench.figures  # noqa: F401  (most of a worker's start-up: done while the run's loop runs)

    line = sys.stdin.readline()
    if not line:
        return 0
    try:
        written = draw_part(**json.loads(line))
    except StaleTrace:
        return EXIT_STALE
    except OSError as exc:
        print(json.dumps({"errno": exc.errno, "strerror": exc.strerror, "filename": exc.filename}))
        return EXIT_OS_ERROR
    print(json.dumps(written))
    return 0


class FigureWorkers:
    """Worker processes for one run's figures (a context manager: leaving it ends them)."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"figure workers: expected at least 1, got {workers}")
        self._staging: list[Path] = []
        # (a worker's failure is its exit code: the figures are then drawn in the run's process, which
        # raises what the worker would have said)
        self._procs = [subprocess.Popen([sys.executable, "-P", "-m", "bench.figure_workers"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                       for _ in range(workers)]

    @property
    def workers(self) -> int:
        return len(self._procs)

    def __enter__(self) -> FigureWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the workers (after what they are drawing) and remove what a drawing never collected."""
        for proc in self._procs:
            _close(proc.stdin)
        for proc in self._procs:
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            _close(proc.stdout)
        for staging in self._staging:
            shutil.rmtree(staging, ignore_errors=True)

    def draw(self, trace_path: Path, trace: Trace, staging: Path, *, title: str,
             events: Sequence[tuple[float, str]] = (), controller_kind: str | None = None) -> Drawing:
        """Start drawing the run's figures into the new directory ``staging`` (from ``trace_path``, which
        must hold ``trace``'s rows); :meth:`Drawing.write` collects them. Once per set of workers."""
        if self._staging:
            raise RuntimeError("figure workers draw one run's figures: this set has drawn already")
        staging.mkdir(parents=True)
        self._staging.append(staging)
        for part, proc in enumerate(self._procs):
            job = {"trace_path": str(trace_path), "rows": trace.length, "part": part, "parts": self.workers,
                   "out_dir": str(staging), "title": title, "events": [list(e) for e in events],
                   "controller_kind": controller_kind}
            try:
                assert proc.stdin is not None
                proc.stdin.write(json.dumps(job) + "\n")
            except (OSError, ValueError):       # (a worker that is gone: collected as failed)
                pass
            _close(proc.stdin)
        return Drawing(self, staging, trace, title, tuple(events), controller_kind)

    def _results(self) -> list[tuple[int, str]] | None:
        """What the workers wrote; None when one of them failed (other than by an OSError, raised)."""
        written: list[tuple[int, str]] = []
        failed = False
        for proc in self._procs:
            assert proc.stdout is not None
            out = proc.stdout.read()
            code = proc.wait()
            if code == EXIT_OS_ERROR:
                e = json.loads(out)
                raise OSError(e["errno"], e["strerror"], e["filename"])
            if code != 0 or not out.strip():
                failed = True
                continue
            written += [(int(i), str(p)) for i, p in json.loads(out)]
        return None if failed else sorted(written)


@dataclass
class Drawing:
    """Figures being drawn by the workers into ``staging``."""

    workers: FigureWorkers
    staging: Path
    trace: Trace
    title: str
    events: tuple[tuple[float, str], ...]
    controller_kind: str | None

    def write(self, out_dir: Path) -> list[Path]:
        """Wait for the figures and move them into ``out_dir`` (created); their paths, in the order of
        :data:`bench.figures.FIGURE_NAMES` (as :func:`bench.figures.write_figures`). An OSError (the disk
        refused a PNG) is raised; a stale trace file or a worker that failed makes this draw them here."""
        try:
            written = self.workers._results()
            if written is None:
                from bench.figures import write_figures

                return write_figures(self.trace, out_dir, title=self.title, events=self.events,
                                     controller_kind=self.controller_kind)
            out_dir.mkdir(parents=True, exist_ok=True)
            paths = [out_dir / Path(source).name for _, source in written]
            for (_, source), path in zip(written, paths, strict=True):
                os.replace(source, path)
            return paths
        finally:
            shutil.rmtree(self.staging, ignore_errors=True)


def _close(stream: Any) -> None:
    if stream is not None and not stream.closed:
        with contextlib.suppress(OSError):     # (a broken pipe to a worker that is gone)
            stream.close()


if __name__ == "__main__":
    sys.exit(main())
