"""``maglev-bench up`` / ``cmd`` / ``watch``: a bench kept running, commanded and watched over its plane."""

from __future__ import annotations

import contextlib
import io
import json
import threading
from pathlib import Path

import pytest

from bench import interactive
from bench.cli import main as cli_main
from bench.config import load_config
from bench.orchestrator import BenchError
from bench.telemetry import endpoint, free_port
from tests.up_bench import up_in_thread


def test_up_cmd_and_watch(tmp_path: Path) -> None:
    port = free_port()
    cfg = load_config(overrides=["level=sil", "controller.kind=pose", f"telemetry.listen_port={port}"])
    ep = endpoint("127.0.0.1", port)
    with up_in_thread(cfg, tmp_path / "up") as up:
        assert f"endpoint {ep}" in up.banner.getvalue()
        out = io.StringIO()
        assert interactive.cmd(cfg.telemetry, ep, "levitate", [], 30.0, stream=out) == interactive.EXIT_OK
        lifted = json.loads(out.getvalue())
        assert lifted["command"] == "levitate"
        seen = io.StringIO()
        marker = threading.Timer(1.0, lambda: cli_main(["cmd", "mark", "label=hello", "--endpoint", ep]))
        marker.start()
        assert interactive.watch(cfg.telemetry, ep, duration_s=3.0, stream=seen) == interactive.EXIT_OK
        marker.join()
        lines = seen.getvalue().splitlines()
        assert any("LIFTING" in line or "LEVITATING" in line for line in lines), lines
        assert any("[phase] hello" in line for line in lines), lines
        # the bench keeps its own time going (pace realtime): it advanced while we watched
        out = io.StringIO()
        assert interactive.cmd(cfg.telemetry, ep, "status", [], 10.0, stream=out) == interactive.EXIT_OK
        assert json.loads(out.getvalue())["t_s"] > lifted["t_s"] + 0.5
        assert interactive.cmd(cfg.telemetry, ep, "move", ["distance_m=far", "duration_s=2"], 10.0) == \
            interactive.EXIT_USAGE
        assert interactive.cmd(cfg.telemetry, ep, "levitate", [], 10.0) == interactive.EXIT_REFUSED
        assert cli_main(["cmd", "pose", "on=true", "--endpoint", ep]) == 0
        assert cli_main(["cmd", "shutdown", "--endpoint", ep]) == 0
        up.thread.join(60)
        assert not up.thread.is_alive()
    assert not up.errors, up.errors
    assert "stopped" in up.banner.getvalue()
    events = [json.loads(line)["event"] for line in (tmp_path / "up" / "controller_events.jsonl").read_text()
              .splitlines()]
    assert "state LANDING" in events and events[-1] == "state IDLE"      # shutdown landed the tray first


def test_up_refuses_what_it_cannot_do(tmp_path: Path) -> None:
    with pytest.raises(BenchError, match="up runs the CAN levels"):
        interactive.up(load_config(overrides=["level=mil"]), tmp_path / "x")
    with pytest.raises(BenchError, match="up needs the telemetry plane"):
        interactive.up(load_config(overrides=["level=sil", "telemetry.enabled=false"]), tmp_path / "x")


def test_cli_plane_arguments_are_checked(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["cmd", "status", "--endpoint", "http://x"]) == 2
    assert "expected a Zenoh endpoint" in capsys.readouterr().err
    assert cli_main(["cmd", "status", "--bench-id", "a/b"]) == 2
    assert "telemetry.bench_id = 'a/b'" in capsys.readouterr().err
    assert cli_main(["cmd", "status", "--endpoint", endpoint("127.0.0.1", free_port())]) == 2
    assert "no bench listening at" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad_duration:      # (argparse: the value is refused as it is parsed)
        cli_main(["watch", "--duration", "0"])
    assert bad_duration.value.code == 2
    assert cli_main(["cmd", "move", "distance", "--endpoint", endpoint("127.0.0.1", free_port())]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
    assert cli_main(["run", "levitation", "--out", "/tmp/x", "--viewer", "teleport"]) == 2
    assert "--viewer 'teleport'" in capsys.readouterr().err


def test_land_replies_once_down_and_never_ok_for_a_drop(tmp_path: Path) -> None:
    """``cmd land`` on ``up --pace manual`` (sil) runs bench time through the landing and replies once the
    tray is down: ok ("landed": true) for a landing with a sensor lost (issue 12's case); an error naming
    the drop when the controller drops the tray on the way (a coil driver tripped just before)."""
    port = free_port()
    cfg = load_config(overrides=["level=sil", f"telemetry.listen_port={port}"])
    ep, tc = endpoint("127.0.0.1", port), cfg.telemetry
    with up_in_thread(cfg, tmp_path / "up", pace="manual") as up:
        assert interactive.cmd(tc, ep, "levitate", [], 30.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "run-until", ["t_s=2"], 60.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "inject", ["fault=sensor-lost", "channel=3"], 30.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "run-until", ["t_s=2.5"], 60.0) == interactive.EXIT_OK
        out = io.StringIO()
        assert interactive.cmd(tc, ep, "land", [], 60.0, stream=out) == interactive.EXIT_OK
        reply = json.loads(out.getvalue())
        assert reply["landed"] is True and 1.5 <= reply["landing_s"] <= 2.5, reply
        assert interactive.cmd(tc, ep, "inject", ["fault=clear"], 30.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "levitate", [], 30.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "run-until", ["t_s=7"], 60.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "inject", ["fault=coil-trip", "channel=0"], 30.0) == interactive.EXIT_OK
        err, out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err):
            code = interactive.cmd(tc, ep, "land", [], 60.0, stream=out)
        assert code != interactive.EXIT_OK, out.getvalue()
        msg = err.getvalue()
        assert "dropped the tray" in msg and "dropping: the gaps at left magnet" in msg, msg
    assert not up.errors, up.errors
