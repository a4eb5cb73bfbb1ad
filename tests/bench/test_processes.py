"""The parts of the orchestrator alone, without a bench: the process set's death bookkeeping (the hub's death
named as the cause of the deaths it brings, the recorder's only a loss of the recording), a dead child
named with its exit code and log, and the supervisor node's request/acknowledgement over a virtual bus."""

from __future__ import annotations

import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from bench.errors import BenchError, BenchProcessError, BenchRefused
from bench.processes import Child, ProcessSet
from bench.recording import Recording
from bench.supervisor_node import SupervisorNode
from drivers.codec import TrayCodec
from drivers.frames import BenchCommand, BenchRequest, ControllerStatus
from drivers.transport import BusConfig, open_bus


class _DeadHub:
    pid = 0
    death_detail = "the CAN hub process died"

    def alive(self) -> bool:
        return False


class _DeadProc:
    pid = 4242

    def poll(self) -> int:
        return -9


def _procs(tmp_path: Path) -> tuple[ProcessSet, list[tuple[str, str]]]:
    events: list[tuple[str, str]] = []
    procs = ProcessSet(tmp_path, lambda: 1.25, lambda label, kind="info": events.append((label, kind)))
    return procs, events


def test_a_death_after_the_hub_died_names_the_hub_as_the_cause(tmp_path: Path) -> None:
    procs, events = _procs(tmp_path)
    procs.hub = _DeadHub()  # type: ignore[assignment]
    procs.note_death("controller", "controller process (pid 7) exited with code 1")
    assert set(procs.deaths) == {"hub", "controller"}
    assert procs.deaths["controller"].after_hub and not procs.deaths["hub"].after_hub
    assert procs.deaths["controller"].detail.endswith("after the CAN hub process died")
    first = procs.first_death()
    assert first is not None and first.name == "hub" and first.t_s == 1.25
    assert [label for label, _ in events] == ["process death: the CAN hub process died",
                                              "process death: controller process (pid 7) exited with code 1 "
                                              "after the CAN hub process died"]
    procs.note_death("controller", "again")          # only the first death of each is kept
    assert "again" not in procs.deaths["controller"].detail


@pytest.mark.parametrize("noticed_first", ["controller", "hub", "plant-emulator"])
def test_a_hosted_hub_dies_of_its_host_s_death_which_is_the_cause(tmp_path: Path, noticed_first: str) -> None:
    """bus.hub_server = hosted: whichever death the watch notices first (the controller's connection reset,
    the hub's port, the emulator's exit), the plant emulator's death is the cause, the hub's and the
    controller's its consequences, and the emulator's death is the first event."""
    from types import SimpleNamespace

    from drivers.hosted_hub import HostedHub

    procs, events = _procs(tmp_path)
    with HostedHub("plant-emulator") as hub:
        dead = _DeadProc()
        hub.attach(dead, tmp_path / "plant.log")  # type: ignore[arg-type]
        procs.hub = hub
        procs.children.append(SimpleNamespace(name="plant-emulator", proc=dead))  # type: ignore[arg-type]
        detail = {"controller": "controller process (pid 7) exited with code 1", "hub": hub.death_detail,
                  "plant-emulator": "plant-emulator process (pid 4242) exited with code -9"}
        procs.note_death(noticed_first, detail[noticed_first])
        for name in ("controller", "hub", "plant-emulator"):
            procs.note_death(name, detail[name])
    plant, hub_death, ctrl = (procs.deaths[n] for n in ("plant-emulator", "hub", "controller"))
    assert not plant.after_hub and hub_death.after_hub and ctrl.after_hub
    assert plant.detail == "plant-emulator process (pid 4242) exited with code -9"
    assert hub_death.detail == "the CAN hub died with the plant-emulator process that hosts it"
    assert ctrl.detail.endswith("after the CAN hub died with the plant-emulator process that hosts it")
    first = procs.first_death()
    assert first is not None and first.name == "plant-emulator"
    assert events[0][0] == "process death: plant-emulator process (pid 4242) exited with code -9", events
    assert len(events) == 3


def test_a_hosted_hub_is_not_killed_on_its_own(tmp_path: Path) -> None:
    from drivers.hosted_hub import HostedHub

    procs, _ = _procs(tmp_path)
    with HostedHub("plant-emulator") as hub:
        procs.hub = hub
        with pytest.raises(BenchError, match=r"hosted by the plant-emulator process.*bus\.hub_server = fast"):
            procs.kill("hub")


def test_a_dead_recorder_loses_only_the_recording(tmp_path: Path) -> None:
    procs, _ = _procs(tmp_path)
    recording = Recording(tmp_path, procs, [])
    assert recording.lost is None
    procs.note_death("recorder", "recorder process (pid 9) exited with code -9")
    assert procs.first_death() is None and procs.recorder is None
    assert recording.lost is not None
    assert recording.lost.startswith("recorder process (pid 9) exited with code -9 at bench time 1.250 s")
    assert "telemetry.rrd ends there" in recording.lost


def test_a_dead_child_is_named_with_its_exit_code_and_its_log(tmp_path: Path) -> None:
    procs, _ = _procs(tmp_path)
    child = Child("plant-emulator", [sys.executable, "-c", "print('no plate'); raise SystemExit(3)"],
                  tmp_path / "plant.log")
    procs.children.append(child)
    try:
        child.proc.wait(30)
        with pytest.raises(BenchProcessError, match=r"plant-emulator process \(pid \d+\) exited with code 3: "
                                                     r"no plate"):
            procs.check()
        assert not procs.alive("plant-emulator") and procs.alive("controller")
    finally:
        procs.stop()
    assert procs.exit_codes == {"plant-emulator": 3} and not procs.children


def test_the_node_returns_the_acknowledging_status_and_raises_a_logged_refusal(tmp_path: Path) -> None:
    """The controller's side is played by a thread on the same virtual bus: it answers each request with
    the status carrying its id; the second time it logs a refusal first (as the controller does)."""
    cfg = BusConfig("virtual", f"maglev-test-{uuid.uuid4().hex[:8]}")
    codec = TrayCodec()
    node = SupervisorNode(codec, tmp_path, lambda: 0.0, lambda: None, lambda: None, [])
    node.open(cfg)
    stop = threading.Event()
    answered: list[int] = []

    def controller() -> None:
        with open_bus(cfg) as bus:
            while not stop.is_set():
                msg = bus.recv(timeout=0.02)
                if msg is None:
                    continue
                value = codec.decode(msg)
                if isinstance(value, BenchRequest):
                    if answered:
                        (tmp_path / "controller_events.jsonl").write_text(
                            '{"t": 0.0, "event": "request LEVITATE refused: already levitating"}\n')
                    answered.append(value.request_id)
                    bus.send(codec.encode(ControllerStatus(state=1, fault_code=0, counter=0, deadline_misses=0,
                                                           request_id=value.request_id)))

    th = threading.Thread(target=controller, daemon=True)
    th.start()
    try:
        time.sleep(0.1)
        status = node.request(BenchCommand.LEVITATE, timeout_s=10.0)
        assert status.request_id == answered[0] == 1
        with pytest.raises(BenchRefused, match="already levitating"):
            node.request(BenchCommand.LEVITATE, timeout_s=10.0)
    finally:
        stop.set()
        th.join(2.0)
        node.stop_reader()
        node.close_bus()
        node.close_log()
    assert (tmp_path / "can.log").stat().st_size > 0     # (the supervisor's own text; the bench merges it at the end)
