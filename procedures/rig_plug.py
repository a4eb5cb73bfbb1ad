"""What every rig's bench plug offers the procedures and the runner: the common base of the tray's
:class:`procedures.plug.BenchPlug` and the EMS rig's :class:`procedures.ems_plug.EmsBenchPlug`.

Each rig's plug derives from :class:`RigPlug` and implements it whole; neither derives from the other, so an
EMS plug has no tray methods that could only raise, and the two plug modules do not import each other. The
runner's rig-independent phases (``save_timeline``) take a ``RigPlug``; OpenHTF substitutes the run's
concrete class for it (``auto_placeholder``)."""

from __future__ import annotations

import abc
from collections.abc import Callable

from openhtf.core import base_plugs

from bench.config import BenchConfig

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

    def loop_stats(self) -> dict[str, float]:
        """CAN levels: the controller loop's period and latency statistics over the run
        (``procedures.analysis.loop_statistics``; the phase ``procedures.common.make_loop_timing_phase``)."""
        raise NotImplementedError(f"{type(self).__name__}: no loop statistics at level {self.config.level!r}")
