"""What every rig's bench plug offers the procedures and the runner: the common base of the tray's
:class:`procedures.plug.BenchPlug` and the EMS rig's :class:`procedures.ems_plug.EmsBenchPlug`.

Each rig's plug derives from :class:`RigPlug` and implements it whole; neither derives from the other, so an
EMS plug has no tray methods that could only raise, and the two plug modules do not import each other. The
runner's rig-independent phases (``save_timeline``) take a ``RigPlug``; OpenHTF substitutes the run's
concrete class for it (``auto_placeholder``).

What a run leaves in its directory is the plug's to say, through the three methods the runner calls on
every rig's plug, in this order: :meth:`RigPlug.save_timeline` (the tear-down, even after a failure),
:meth:`RigPlug.finish_records` (after the tear-down: the bench's processes have stopped) and
:meth:`RigPlug.render_jobs` (the figures and any recording, drawn where the runner's renderer draws). Every
write goes through the runner's ``save`` (:data:`bench.rendering.Saver`), which keeps a failed one for the
record and lets the others go on."""

from __future__ import annotations

import abc
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from openhtf.core import base_plugs

from bench.config import BenchConfig
from bench.rendering import Renderer, Saver
from bench.trace import Trace

ProgressFn = Callable[[float, str], None]


class RigPlug(base_plugs.BasePlug, abc.ABC):
    """A bench for procedures, whatever the rig. Times are bench time [s]."""

    auto_placeholder = True
    config: BenchConfig
    progress: ProgressFn | None = None

    @property
    @abc.abstractmethod
    def events(self) -> list[tuple[float, str]]:
        """The run's timeline so far: ``(bench time, label)``."""

    @abc.abstractmethod
    def mark(self, label: str) -> None:
        """Put a labelled event on the run's timeline (phase boundaries and the like)."""

    renders_in_pool: ClassVar[bool] = False
    """Its :meth:`render_jobs` hand work to the runner's renderer (at ``mil`` the runner then starts helper
    processes with the run, which import matplotlib and Rerun meanwhile: ``bench.render_pool``)."""

    @abc.abstractmethod
    def save_timeline(self, out: Path, test: Any, save: Saver) -> None:
        """The tear-down's save: the run's signals and events into the run directory ``out`` (through
        ``save``), whatever the phases did; ``test`` is OpenHTF's test API (``test.attach``)."""

    def finish_records(self, out: Path, save: Saver, *, remove_journals: bool) -> None:
        """After the tear-down (the processes stopped): what came after :meth:`save_timeline` (the last
        events, journals folded into the trace; ``remove_journals``: no write failed so far, so journals
        the trace reproduces may go). Default: nothing."""

    def render_jobs(self, out: Path, renderer: Renderer, save: Saver, *, figures: bool,
                    title: str) -> list[Callable[[], object]]:
        """What is drawn once the run's records are saved, as jobs the runner runs (at once, when its
        renderer works elsewhere); ``figures``: the operator wants the PNGs (``--no-figures`` not given).
        Default: :meth:`write_figures` into ``out/figures``, in this process."""
        if not figures:
            return []
        return [lambda: save(out / "figures", lambda: self.write_figures(out / "figures", title))]

    def write_figures(self, fig_dir: Path, title: str) -> list[Path]:
        """The run's PNGs in ``fig_dir`` (created) and their paths (the default :meth:`render_jobs`);
        default: none."""
        return []

    @property
    def write_errors(self) -> list[str]:
        """The records the bench's own parts could not write (a full disk under a process's journal), each
        one line for the run's record (``bench.records.describe_write_error``); default: none."""
        return []

    @property
    def run_trace(self) -> Trace | None:
        """The run's trace in memory, for the caller of ``bench.runner.run_procedure`` (the tray's; None for a
        rig whose records are its own layout)."""
        return None

    def loop_stats(self) -> dict[str, float]:
        """CAN levels: the controller loop's period and latency statistics over the run
        (``procedures.analysis.loop_statistics``; the phase ``procedures.common.make_loop_timing_phase``)."""
        raise NotImplementedError(f"{type(self).__name__}: no loop statistics at level {self.config.level!r}")
