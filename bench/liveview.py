"""The served Rerun viewer of ``maglev-bench run|up --viewer serve`` and ``maglev-bench view DIR``.

``--viewer serve`` on the command line: the command itself hosts the viewer (gRPC proxy and web viewer on
127.0.0.1, :class:`bench.recorder.ServedViewer`) before the bench starts, the recorder streams the live
view to it (``telemetry.viewer = "connect"`` in the run's configuration, with its URL), and after the
bench stopped the viewer keeps serving for ``telemetry.viewer_linger_s`` (default: until Ctrl-C), so a
browser that comes late still finds it. At ``mil`` (no live plane) the viewer serves the finished
``telemetry.rrd`` after the run. ``view DIR`` serves a recorded run's ``telemetry.rrd``.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from bench.config import BenchConfig

if TYPE_CHECKING:
    from bench.recorder import ServedViewer

EXIT_OK, EXIT_USAGE = 0, 2


class ViewError(ValueError):
    """A bad ``view`` request (the message names the bad value and what was expected)."""


@contextlib.contextmanager
def hosted_viewer(cfg: BenchConfig, overrides: list[str],
                  stream: TextIO | None = None) -> Iterator[ServedViewer | None]:
    """For ``telemetry.viewer = "serve"`` at a CAN level: host the viewer here for the bench's lifetime and
    append the overrides that point the recorder at it; else nothing. Yields the viewer (or None)."""
    out = stream if stream is not None else sys.stdout
    tc = cfg.telemetry
    if tc.viewer != "serve" or cfg.level == "mil" or not (tc.enabled and tc.record):
        yield None
        return
    from bench.recorder import ServedViewer  # (Rerun: imported only when a viewer is served)

    with ServedViewer(tc.viewer_port, tc.web_viewer_port) as viewer:
        overrides += ["telemetry.viewer=connect", f"telemetry.viewer_url={viewer.grpc_url}"]
        print(f"live viewer: {viewer.web_url}", file=out, flush=True)
        yield viewer


def linger(viewer: ServedViewer | None, cfg: BenchConfig, run_dir: Path | None, stream: TextIO | None = None) -> None:
    """After the bench stopped: keep ``viewer`` serving for
    ``telemetry.viewer_linger_s`` (-1: until Ctrl-C). At ``mil`` with ``viewer = "serve"`` there was no
    live viewer: serve the run's finished recording instead."""
    out = stream if stream is not None else sys.stdout
    tc = cfg.telemetry
    seconds = tc.viewer_linger_s
    if seconds == 0:
        return
    own: ServedViewer | None = None
    if viewer is None:
        rrd = run_dir / "telemetry.rrd" if run_dir is not None else None
        if tc.viewer != "serve" or cfg.level != "mil" or rrd is None or not rrd.is_file():
            return
        from bench.errors import ViewerError
        from bench.recorder import ServedViewer  # (Rerun: only to serve the recording)

        try:
            own = ServedViewer(tc.viewer_port, tc.web_viewer_port, [rrd])
        except ViewerError as exc:
            print(f"viewer: {exc}", file=sys.stderr)
            return
        viewer = own
    until = "until Ctrl-C" if seconds < 0 else f"for {seconds:g} s (Ctrl-C stops it sooner)"
    print(f"the viewer keeps serving {until}: {viewer.web_url}", file=out, flush=True)
    try:
        viewer.wait(None if seconds < 0 else seconds)
    except KeyboardInterrupt:
        pass
    finally:
        if own is not None:
            own.stop()
    print("viewer stopped", file=out, flush=True)


def recording_path(target: Path) -> Path:
    """``DIR/telemetry.rrd`` of a run directory, or an ``.rrd`` file itself (ViewError otherwise)."""
    if target.is_dir():
        rrd = target / "telemetry.rrd"
        if not rrd.is_file():
            raise ViewError(f"{target}: no telemetry.rrd in it (expected the directory of a run with its "
                            f"recording, e.g. runs/eccentric-load)")
        return rrd
    if target.is_file() and target.suffix == ".rrd":
        return target
    raise ViewError(f"{target}: not a run directory or an .rrd file")


def view(target: Path, grpc_port: int, web_port: int, duration_s: float | None = None,
         stream: TextIO | None = None) -> int:
    """Serve a recorded run on 127.0.0.1 (web viewer and gRPC) until Ctrl-C or ``duration_s``."""
    from bench.errors import ViewerError
    from bench.recorder import ServedViewer

    out = stream if stream is not None else sys.stdout
    try:
        rrd = recording_path(target)
        if grpc_port == web_port:
            raise ViewError(f"--port and --web-port are both {grpc_port}: expected two different ports")
        viewer = ServedViewer(grpc_port, web_port, [rrd])
    except (ViewError, ViewerError) as exc:
        print(f"maglev-bench view: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with viewer:
        print(f"serving {rrd} on 127.0.0.1\n  web viewer: {viewer.web_url}\n  gRPC: {viewer.grpc_url} "
              f"(a native viewer: rerun --bind 127.0.0.1 --connect {viewer.grpc_url})\n  "
              f"{'Ctrl-C stops it' if duration_s is None else f'for {duration_s:g} s (Ctrl-C stops it sooner)'}",
              file=out, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            viewer.wait(duration_s)
    return EXIT_OK
