"""``watch`` as an operator sees it (a live panel in a real terminal, tmux; the plain line mode), the bench
going away, and what ``cmd`` answers."""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from bench import interactive
from bench.cli import main as cli_main
from bench.command_plane import COMMANDS
from bench.config import load_config
from bench.telemetry import endpoint, free_port
from tests.up_bench import up_in_thread

REPO = Path(__file__).resolve().parents[2]


def test_cmd_and_watch_do_not_import_the_bench() -> None:
    """`cmd`'s reply took about 2.5 s, most of it importing the bench's own modules (the orchestrator,
    the controller's compiled kernels) that a client never uses."""
    code = ("import sys; from bench import interactive, watch_view; "
            "print(sorted(m for m in ('bench.orchestrator', 'controller.kernels', 'bench.hosts.plant_process') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_cmd_help_lists_every_verb_with_its_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli_main(["cmd", "--help"])
    text = capsys.readouterr().out
    for spec in COMMANDS.values():
        assert f"\n  {spec.verb}" in text, spec.verb
        for a in spec.args:
            assert f"{a.name}=<" in text, (spec.verb, a.name)
    assert "distance_m=<-1..1.5 m>" in text and "[start_s=<0..86400 s>]" in text
    assert "sensor-bias -5000..5000 um" in text           # inject's per-fault value ranges, from its check


def _tmux(sock: str, *args: str) -> str:
    return subprocess.run(["tmux", "-L", sock, *args], capture_output=True, text=True, timeout=30).stdout


def _wait_pane(sock: str, *needles: str, timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    screen = ""
    while time.monotonic() < deadline:
        screen = _tmux(sock, "capture-pane", "-p", "-t", "w")
        if all(n in screen for n in needles):
            return screen
        time.sleep(0.3)
    raise AssertionError(f"{needles} not on the screen:\n{screen}")


def test_watch_panel_plain_lines_bench_gone_and_cmd_replies(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    cfg = load_config(overrides=["level=sil", f"telemetry.listen_port={port}"])
    ep = endpoint("127.0.0.1", port)
    sock = f"maglev-watch-{uuid.uuid4().hex[:8]}"
    tmux = shutil.which("tmux")
    plain_out = io.StringIO()
    plain_rc: list[int] = []
    watcher: threading.Thread | None = None
    try:
        with up_in_thread(cfg, tmp_path / "up", ready_s=90, join_s=90) as up:
            assert "controller 'proposed' (no pose control" in up.banner.getvalue()
            # cmd: the state after the request took effect, not before
            out = io.StringIO()
            assert interactive.cmd(cfg.telemetry, ep, "levitate", [], 30.0, stream=out) == interactive.EXIT_OK
            reply = json.loads(out.getvalue())
            assert (reply["state_before"], reply["state"]) == ("IDLE", "LIFTING"), reply
            assert interactive.cmd(cfg.telemetry, ep, "pose", ["on=true"], 30.0) == interactive.EXIT_REFUSED
            assert "start the bench with --set controller.kind=pose" in capsys.readouterr().err
            # the panel, in a real terminal
            if tmux is not None:
                _tmux(sock, "new-session", "-d", "-s", "w", "-x", "132", "-y", "40",
                      f"cd {REPO} && {sys.executable} -m bench.cli watch --endpoint {ep}; echo EXIT=$?; sleep 120")
                screen = _wait_pane(sock, "LEVITATING", "gap sensors", "8/20 valid", "coil currents [A] (actual)")
                assert "pose, truth" in screen and " um " in screen and " mrad" in screen
                assert re.search(r"│ x\s+\+0\.0", screen) and "L ####......  R ####......" in screen
                assert re.search(r"│ faults\s+none", screen), screen
                assert cli_main(["cmd", "mark", "label=seen-in-the-panel", "--endpoint", ep]) == 0
                _wait_pane(sock, "[phase] seen-in-the-panel")
            # the plain line mode (output not a terminal): one line a second, events as they come
            assert interactive.watch(cfg.telemetry, ep, duration_s=2.5, stream=plain_out) == interactive.EXIT_OK
            lines = plain_out.getvalue().splitlines()
            status = [ln for ln in lines if ln.startswith("t ")]
            assert status and all("sensors 8/20 valid [L ####......  R ####......]" in ln for ln in status), lines
            assert all(" x +0.0" in ln and " um " in ln and " mrad" in ln for ln in status), status
            # the bench goes away: every watcher says so and exits 3
            plain_out = io.StringIO()
            watcher = threading.Thread(target=lambda: plain_rc.append(interactive.watch(cfg.telemetry, ep,
                                                                                       stream=plain_out)))
            watcher.start()
            time.sleep(2.0)
            assert cli_main(["cmd", "shutdown", "--endpoint", ep]) == 0
            up.thread.join(90)
            assert not up.thread.is_alive()
            watcher.join(30)
            assert plain_rc == [interactive.EXIT_GONE], plain_out.getvalue()[-500:]
            assert "bench gone: 'bench1'" in plain_out.getvalue().splitlines()[-1]
            if tmux is not None:
                screen = _wait_pane(sock, "bench gone", "EXIT=3", timeout_s=30)
                assert "GONE" in screen
                (tmp_path / "panel.txt").write_text(screen)
    finally:
        if watcher is not None:
            watcher.join(30)
        if tmux is not None:
            _tmux(sock, "kill-server")
    assert not up.errors, up.errors
