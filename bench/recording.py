"""The telemetry recording of a CAN bench run: the recorder process's lifecycle and ``DIR/recording.json``.

The recorder (``python -m bench.recorder``) is started with the other processes, goes on once
``DIR/config.json`` is written and must listen before the nodes go (:meth:`Recording.wait_up`). At the end,
after the publishers stopped, it takes their ends of stream and closes ``DIR/telemetry.rrd``
(:meth:`Recording.finish`). A recorder that died loses only the recording (the rows files are the record
of truth): what its file holds is then counted by reading it back. ``DIR/recording.json`` says what the
recording holds in every case.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import BenchStartError
from bench.processes import START_TIMEOUT_S, ProcessSet
from bench.records import CONTROLLER_ROW, PLANT_ROW, atomic_write_json, describe_write_error, read_rows
from bench.telemetry import Telemetry
from drivers.hub import python_argv

RECORDER_FINISH_S = 15.0           # the recorder's finish (ends of stream, the .rrd closed) at most this long
TRAY_PROCESSES: Mapping[str, str] = {"plant": "plant-emulator", "controller": "controller"}
TRAY_ROWS: Sequence[tuple[str, np.dtype]] = (("plant.bin", PLANT_ROW), ("controller.bin", CONTROLLER_ROW))


class Recording:
    """The recorder process of one run (held in ``procs.recorder``, watched with the others) and what its
    recording holds (:attr:`result`, also written to ``DIR/recording.json``). ``write_errors`` is the bench's
    list of records the disk refused (appended to). ``processes``: publisher (telemetry node) -> the name of
    its process in ``procs.exit_codes``; ``rows``: the rows files (name in ``out_dir``, dtype) that remain the
    record of truth (defaults: the tray's; the EMS session names its own)."""

    def __init__(self, out_dir: Path, procs: ProcessSet, write_errors: list[str], *,
                 processes: Mapping[str, str] = TRAY_PROCESSES,
                 rows: Sequence[tuple[str, np.dtype]] = TRAY_ROWS) -> None:
        self.out_dir = out_dir
        self.procs = procs
        self.write_errors = write_errors
        self.processes = processes
        self.rows = rows
        self.result: dict[str, Any] = {}     # the recorder's finish reply (samples per entity, ...)

    @property
    def lost(self) -> str | None:
        """The recorder died: why the recording ends early (the rows files remain the record)."""
        death = self.procs.deaths.get("recorder")
        if death is None:
            return None
        names = ", ".join(name for name, _ in self.rows)
        return (f"{death.detail} at bench time {death.t_s:.3f} s: telemetry.rrd ends there, the rows files "
                f"({names}) hold the whole run")

    def spawn(self, config_path: Path) -> None:
        """The recorder process, started at once; it waits for its go to read ``config_path``."""
        from bench.recorder import analytics_off_env

        self.procs.recorder = self.procs.spawn("recorder", [*python_argv("-m", "bench.recorder"), "--config",
                                                            str(config_path), "--out", str(self.out_dir)],
                                               self.out_dir / "recorder.log", env=analytics_off_env())

    def wait_up(self, telemetry: Telemetry) -> None:
        """The recorder reads config.json (written now) and comes up: wait until it listens."""
        recorder = self.procs.recorder
        assert recorder is not None
        recorder.go()
        deadline = time.monotonic() + START_TIMEOUT_S
        while "recorder" not in telemetry.alive("recorder", timeout_s=0.5):
            recorder.check()
            if time.monotonic() > deadline:
                raise BenchStartError(f"the recorder did not come up within {START_TIMEOUT_S:.0f} s: "
                                      f"{recorder.tail()}")
            time.sleep(0.005)       # (a liveliness query without the token answers in microseconds)

    def finish(self, telemetry: Telemetry | None, publishers: list[str], disk_full: str | None) -> None:
        """After the publishers stopped: the recorder takes their ends of stream, closes the .rrd, exits
        (:meth:`ProcessSet.reap_recorder` waits for it). ``disk_full``: the free-space watch's verdict."""
        from bench.command_plane import CommandRefused
        from bench.telemetry import NoBench
        from bench.telemetry_schema import decode_json, encode_json

        recorder = self.procs.recorder
        if recorder is not None and (not recorder.went or telemetry is None):
            recorder.stop()      # the bench never came up: nothing was recorded
            self.procs.recorder = None
            self._write({"ok": False, "error": "the bench did not come up: nothing was recorded"})
            return
        if recorder is None or telemetry is None:
            if self.lost is not None:
                self._write(self._lost_recording())
            return
        if recorder.proc.poll() is not None:
            self.procs.note_death("recorder", f"recorder process (pid {recorder.proc.pid}) exited with code "
                                              f"{recorder.proc.poll()}")
            self._write(self._lost_recording())
            return
        # Only a process that ended cleanly sent its end of stream: a killed one is not waited for.
        process_of = self.processes
        # (SIGTERM is the bench's own stop: such a process may well have sent its end of stream first)
        exit_codes = self.procs.exit_codes
        clean = [p for p in publishers if exit_codes.get(process_of[p], 0) in (0, -signal.SIGTERM)]
        try:
            reply = telemetry.query("recorder/finish", encode_json(
                {"publishers": clean, "wait_s": 5.0}), timeout_s=RECORDER_FINISH_S)
            self.result = decode_json(reply)
            self.result["missing_eos"] = [*self.result.get("missing_eos", []),
                                          *(p for p in publishers if p not in clean)]
        except (NoBench, CommandRefused, ValueError) as exc:
            self.result = {"ok": False, "error": str(exc)}
        # The .rrd is closed (the reply says so): the recorder exits while the rest of the bench stops
        # (reap_recorder waits for it at the end).
        recorder.terminate()
        if disk_full is not None or self.write_errors:
            # The recorder counts what it sent to Rerun; a full disk refused part of it: what the file holds.
            lost = self._lost_recording()
            self.result = {**self.result, "ok": False, "samples_sent": self.result.get("samples"),
                           "samples": lost["samples"], "samples_from": lost["samples_from"],
                           "error": f"the disk filled during the run: {disk_full or self.write_errors[0]}"}
        self._write(self.result)   # what the recording holds, and whose end of stream was missing

    def _lost_recording(self) -> dict[str, Any]:
        """The recorder died: what its file holds, counted by reading it back (a killed recorder leaves no
        footer; Rerun's reader then scans the whole file), and why it ends early."""
        import warnings

        from bench.recorder import read_recording_counts

        path = self.out_dir / "telemetry.rrd"
        out: dict[str, Any] = {"ok": False, "error": self.lost, "path": str(path)}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out["samples"] = read_recording_counts(path)
            out["samples_from"] = "read back from telemetry.rrd as the recorder left it"
        except Exception as exc:     # an unreadable file is itself what the record must say
            out["samples"] = {}
            out["samples_from"] = f"telemetry.rrd unreadable: {type(exc).__name__}: {exc}"
        out["rows"] = {name: int(read_rows(self.out_dir / name, dtype).shape[0])
                       for name, dtype in self.rows}
        return out

    def _write(self, recording: dict[str, Any]) -> None:
        self.result = recording
        try:
            atomic_write_json(self.out_dir / "recording.json", recording, reserve=True)
        except OSError as exc:
            self.write_errors.append(describe_write_error(self.out_dir / "recording.json", exc))
