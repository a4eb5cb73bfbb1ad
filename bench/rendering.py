"""What draws a run's figures and writes its ``mil`` recording, as the rigs' plugs see it: the
:class:`Renderer` protocol (implemented by ``bench.render_pool``: in the run's process or in warm helper
processes) and the :data:`Saver` the runner hands the plugs with it.

A rig's plug (``procedures.rig_plug.RigPlug``) describes *what* its records and figures are; the runner
decides *where* they are drawn and keeps each write error for the record. This module is the seam between
the two, in the bench's runtime layer, so the plugs need nothing of the runner's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from bench.config import BenchConfig
    from bench.trace import Trace

Saver = Callable[[Path, Callable[[], object]], bool]
"""``save(path, write)``: runs ``write()``; an OSError it raises is kept for the record as ``path`` not
written (with the room left on its disk), and the run's other records are still written. True: written."""


class Renderer(Protocol):
    """Draws a run's figures and writes its ``mil`` recording into the paths it is given. ``concurrent``:
    its jobs may be waited on from several threads at once (they run elsewhere)."""

    concurrent: bool

    def figures(self, trace: Trace, out_dir: Path, *, title: str, events: Sequence[tuple[float, str]],
                controller_kind: str | None) -> list[Path]:
        """The run's PNGs in ``out_dir`` (bench.figures.write_figures) and their paths."""
        ...

    def recording(self, path: Path, cfg: BenchConfig, trace: Trace, events: Sequence[tuple[float, str]],
                  recording_id: str) -> dict[str, int]:
        """The ``mil`` run's Rerun recording at ``path`` (bench.recorder.write_trace_recording)."""
        ...

    def close(self) -> None:
        """Stop any helper process (waits for it)."""
        ...
