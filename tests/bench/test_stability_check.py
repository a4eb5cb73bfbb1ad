"""The stability check before energising against the nonlinear model-in-the-loop bench, and its refusal on
every path that energises: a procedure (mil, sil: before anything runs), the MIL bench and the controller
itself, and ``maglev-bench cmd levitate`` on ``maglev-bench up`` (also for a load placed at run time)."""

from __future__ import annotations

import contextlib
import io
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bench import interactive
from bench.config import BenchConfig, load_config
from bench.mil import MilBench
from bench.params import controller_params, lift_refusal, loop_spec, plant_params
from bench.runner import run_procedure
from bench.telemetry import endpoint, free_port
from controller.stability import radius_of
from controller.statemachine import State
from controller.tray_controller import ControllerError
from procedures.common import ProcedureError
from procedures.plug import AutoOperator

HOVER_UNTIL_S = 5.0
HELD_UM = 30.0      # hover noise through the PD is ~6 um peak; a growing mode passes this within the run


def _mil_holds(overrides: list[str]) -> tuple[bool, str]:
    """Lift at 0 s, hover to 5 s: held (LEVITATING, within 30 um of the reference over the last 0.5 s) or
    not (tripped, or a mode growing)."""
    cfg = load_config(overrides=["level=mil", "control.allow_unstable=true", *overrides])
    bench = MilBench(cfg, capacity_s=HOVER_UNTIL_S + 1)
    bench.levitate()
    bench.run_until(HOVER_UNTIL_S)
    tr = bench.trace.view()
    last = tr.t > HOVER_UNTIL_S - 0.5
    dev = float(np.max(np.abs(tr.z[last] - tr.z_ref[last]))) * 1e6
    held = bench.controller.state is State.LEVITATING and dev < HELD_UM
    return held, f"{bench.controller.state.name}, {dev:.1f} um, {bench.controller.supervisor.fault_reason}"


@pytest.mark.parametrize("delay", [0, 1, 2, 3])
@pytest.mark.parametrize("rate_hz", [300, 500, 800, 1000, 2000])
def test_verdict_agrees_with_the_nonlinear_bench(rate_hz: int, delay: int) -> None:
    """Spectral radius < 1 exactly where the MIL bench holds the tray (radii from 0.94 to 1.35 over the
    grid; the closest to 1 is 1000 Hz with 2 samples, 1.004: it grows from noise to ~90 um in 5 s)."""
    overrides = [f"control.rate_hz={rate_hz}", f"control.delay_samples={delay}"]
    rho = radius_of(loop_spec(load_config(overrides=overrides)))
    held, what = _mil_holds(overrides)
    assert held == (rho < 1.0), (rho, what)


@pytest.mark.parametrize(("load", "stable"), [("0", True), ("30", False)])
def test_verdict_follows_the_load(load: str, stable: bool) -> None:
    """650 Hz with one sample of delay holds the bare tray (radius 0.998) but not with 30 kg at its centre
    (1.016): the heavier bias point stiffens the magnets' negative stiffness and the roll mode goes."""
    overrides = ["control.rate_hz=650", f"load.mass_kg={load}"]
    rho = radius_of(loop_spec(load_config(overrides=overrides)))
    assert (rho < 1.0) == stable
    held, what = _mil_holds(overrides)
    assert held == stable, (rho, what)


def test_a_procedure_refuses_an_unstable_configuration_before_anything_runs(tmp_path: Path) -> None:
    for level in ("mil", "sil"):
        with pytest.raises(ProcedureError) as err:
            run_procedure("levitation", tmp_path / level, overrides=[f"level={level}", "control.rate_hz=500"],
                          progress=False, figures=False, operator=AutoOperator)
        msg = str(err.value)
        assert "control.rate_hz = 500 with 1 sample of delay" in msg and "spectral radius 1.06" in msg
        assert "stable from about 6" in msg and "control.allow_unstable = true" in msg
        assert not (tmp_path / level).exists()


def test_the_controller_refuses_to_lift_an_unstable_loop() -> None:
    cfg = load_config(overrides=["level=mil", "control.rate_hz=500"])
    params = controller_params(cfg, plant_params(cfg))
    assert params.lift_refusal is not None and "1.06" in params.lift_refusal
    bench = MilBench(cfg, capacity_s=1.0)
    with pytest.raises(ControllerError, match=r"refusing to lift: control\.rate_hz = 500"):
        bench.levitate()
    assert bench.controller.state is State.IDLE
    bench.run_until(0.1)
    assert float(np.max(bench.trace.view().current_cmd)) == 0.0     # never energised
    allowed = load_config(overrides=["level=mil", "control.rate_hz=500", "control.allow_unstable=true"])
    assert controller_params(allowed, plant_params(allowed)).lift_refusal is None
    assert lift_refusal(allowed) is not None       # (the verdict is the same; only the refusal is lifted)


@contextlib.contextmanager
def _up(run_dir: Path, overrides: list[str]) -> Iterator[tuple[BenchConfig, str]]:
    """``maglev-bench up --pace manual`` (sil) in a thread on a free port: (its config, its endpoint)."""
    port = free_port()
    cfg = load_config(overrides=["level=sil", f"telemetry.listen_port={port}", *overrides])
    ready, stop = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            interactive.up(cfg, run_dir, pace="manual", stream=io.StringIO(), ready=ready, stop=stop)
        except BaseException as exc:
            errors.append(exc)

    th = threading.Thread(target=serve, name="up")
    th.start()
    try:
        assert ready.wait(60), errors
        yield cfg, endpoint("127.0.0.1", port)
    finally:
        stop.set()
        th.join(60)
    assert not errors, errors


def _refused(cfg: BenchConfig, ep: str, verb: str) -> str:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = interactive.cmd(cfg.telemetry, ep, verb, [], 30.0)
    assert code == interactive.EXIT_REFUSED, err.getvalue()
    return err.getvalue()


def test_up_refuses_cmd_levitate_unstable_and_for_a_load_placed_at_run_time(tmp_path: Path) -> None:
    """sil: ``cmd levitate`` on ``up`` with 500 Hz is refused by the controller (ok: false, the reason);
    at 650 Hz the bare tray lifts, but after ``cmd load mass_kg=30`` the bench refuses the lift."""
    with _up(tmp_path / "up500", ["control.rate_hz=500"]) as (cfg, ep):
        msg = _refused(cfg, ep, "levitate")
        assert "refusing to lift: control.rate_hz = 500" in msg and "spectral radius 1.06" in msg
    with _up(tmp_path / "up650", ["control.rate_hz=650"]) as (cfg, ep):
        tc = cfg.telemetry
        assert interactive.cmd(tc, ep, "load", ["mass_kg=30", "x_m=0", "y_m=0"], 30.0) == interactive.EXIT_OK
        msg = _refused(cfg, ep, "levitate")
        assert "refusing to lift" in msg and "spectral radius 1.01" in msg and "30 kg load" in msg
        assert interactive.cmd(tc, ep, "load", ["mass_kg=0", "x_m=0", "y_m=0"], 30.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "levitate", [], 30.0) == interactive.EXIT_OK
        assert interactive.cmd(tc, ep, "run-until", ["t_s=2"], 60.0) == interactive.EXIT_OK
        out = io.StringIO()
        assert interactive.cmd(tc, ep, "land", [], 60.0, stream=out) == interactive.EXIT_OK
        assert '"landed": true' in out.getvalue()
