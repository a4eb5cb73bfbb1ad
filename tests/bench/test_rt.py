"""Real-time scheduling policy (bench/rt.py) and the controller's frame log (bench/framelog.py)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import can
import pytest

from bench.config import load_config
from bench.framelog import FrameLog, merge_into_candump
from bench.rt import apply_policy


def test_policy_only_in_real_time_and_when_asked() -> None:
    assert apply_policy(load_config(overrides=["bus.clock=lockstep"]), "controller") is None
    assert apply_policy(load_config(overrides=["bus.clock=realtime", "rt.sched_fifo=false"]), "plant") is None


def test_policy_sets_fifo_and_affinity_or_says_why_not() -> None:
    """On a child process (never on the test runner): granted here as root, else a note that says so."""
    cpu = min(os.sched_getaffinity(0))
    cfg = load_config(overrides=["bus.clock=realtime", f"rt.plant_cpu={cpu}", "rt.priority=10"])
    child = subprocess.Popen(["sleep", "30"])
    try:
        result = apply_policy(cfg, "plant", pid=child.pid)
        assert result is not None
        if result.fifo:
            assert os.sched_getscheduler(child.pid) == os.SCHED_FIFO
            assert os.sched_getparam(child.pid).sched_priority == 10
            assert "SCHED_FIFO priority 10" in result.note
        else:
            assert "SCHED_FIFO refused" in result.note and "CAP_SYS_NICE" in result.note
        assert result.cpus == (cpu,) and os.sched_getaffinity(child.pid) == {cpu}
        missing = apply_policy(load_config(overrides=["bus.clock=realtime", "rt.hub_cpu=1023"]), "hub", pid=child.pid)
        assert missing is not None and missing.cpus is None and "CPU 1023 not available" in missing.note
    finally:
        child.kill()
        child.wait()


def test_frame_log_merges_into_the_candump_log_by_time(tmp_path: Path) -> None:
    log = tmp_path / "can.log"
    writer = can.Logger(str(log))
    writer.on_message_received(can.Message(timestamp=2.0, arbitration_id=0x701, data=b"\x02\x00", is_rx=True))
    writer.stop()
    frames = FrameLog(tmp_path / "frames.bin", buffered=2)
    sent = [can.Message(timestamp=1.0 + k, arbitration_id=0x80 + k, data=bytes(range(k, k + 48)), is_fd=True,
                        bitrate_switch=k % 2 == 0) for k in range(3)]
    for k, msg in enumerate(sent):
        frames.add(msg, rx=k == 1)
    frames.close()
    assert merge_into_candump(log, tmp_path / "frames.bin") == 3
    assert not (tmp_path / "frames.bin").exists()
    back = list(can.LogReader(str(log)))
    assert [m.timestamp for m in back] == [1.0, 2.0, 2.0, 3.0]
    assert back[1].arbitration_id == 0x701          # equal times: the supervisor's line first
    for got, want in zip([back[0], back[2], back[3]], sent, strict=True):
        assert (got.arbitration_id, bytes(got.data), got.is_fd, got.bitrate_switch) == \
            (want.arbitration_id, bytes(want.data), True, want.bitrate_switch)
    assert [m.is_rx for m in (back[0], back[2], back[3])] == [False, True, False]


def test_the_scheduling_probe_counts_every_wake_up_of_every_cpu() -> None:
    """The probe beside every real-time result (bench.rt.scheduling_probe): one sleeper per CPU, a wake-up
    per period, lateness as measured (never negative: a sleep returns at its deadline or after it)."""
    from bench.rt import scheduling_probe

    cpus = tuple(sorted(os.sched_getaffinity(0)))
    probes = scheduling_probe(0.3, 1e-3, priority=1)
    assert [p.cpu for p in probes] == list(cpus)
    for p in probes:
        assert 290 <= p.wakeups <= 302, p           # (0.3 s of 1 ms periods, a late one may skip a deadline)
        p50, p99, p999, mx = p.late_s
        assert 0.0 <= p50 <= p99 <= p999 <= mx < 1.0, p
        assert f"CPU {p.cpu} (" in p.describe()
    with pytest.raises(ValueError, match="positive"):
        scheduling_probe(0.0)
