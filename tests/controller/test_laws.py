"""The plugin control-law path of the tray controller (controller.laws) in process at mil: the bench's
machinery around a user's law (its lifecycle, its errors as faults, the pose-control flag), and the toy
decentralised PD of tests/data/toy_law commanding what the shipped ``pd`` does (to rounding)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from bench.config import load_config
from bench.mil import MilBench
from controller.laws import LawInput, LawSetup
from controller.statemachine import State
from controller.tray_controller import ControllerError

TOY = Path(__file__).resolve().parents[1] / "data" / "toy_law"
HERE = __name__


class Recording:
    """A PD that logs its lifecycle; ``fail_at``: raise from then on; ``nan_at``: return NaN from then on."""

    fail_at = np.inf
    nan_at = np.inf
    calls: ClassVar[list[tuple[str, float]]] = []

    def __init__(self, setup: LawSetup) -> None:
        self.setup = setup
        self.e_prev = np.zeros(setup.n_magnets)
        type(self).calls = []

    def reset(self, t: float, why: str) -> None:
        self.e_prev[:] = 0.0
        type(self).calls.append((why, t))

    def step(self, inp: LawInput) -> Any:
        if inp.t >= self.fail_at:
            raise RuntimeError("coil table missing")
        s = self.setup
        type(self).calls.append(("step", inp.t))
        share = inp.gap_ref_m * np.sqrt(s.mass_kg * 9.81 / (max(int(inp.active.sum()), 1) * s.k_mag))
        e = np.where(inp.valid, inp.gap_m - inp.gap_ref_m, 0.0)
        rate = (e - self.e_prev) / inp.dt
        self.e_prev = e
        out = np.where(inp.valid, share + s.kp_a_per_m * e + s.kd_a_s_per_m * rate, 0.0)
        return np.full(s.n_magnets, np.nan) if inp.t >= self.nan_at else out


class Raising(Recording):
    fail_at = 0.8


class Nan(Recording):
    nan_at = 0.8


def _bench(kind: str) -> MilBench:
    cfg = load_config(overrides=["level=mil", f"controller.kind={kind}", "controller.lift_duration_s=0.5"])
    return MilBench(cfg, capacity_s=5.0)


def test_lifecycle_lift_then_land() -> None:
    b = _bench(f"{HERE}:Recording")
    b.run_until(0.1)
    assert Recording.calls == []                 # no period while the loop is off
    b.levitate()
    b.run_until(1.0)
    assert b.controller.state is State.LEVITATING, b.controller.supervisor.fault_reason
    b.land()
    b.run_until(2.0)
    assert b.controller.state is State.IDLE
    whys = [w for w, _ in Recording.calls if w != "step"]
    assert whys == ["lift", "land"]
    steps = [t for w, t in Recording.calls if w == "step"]
    assert steps[0] >= Recording.calls[0][1] and steps[-1] < Recording.calls[-1][1]
    assert len(steps) == round((Recording.calls[-1][1] - Recording.calls[0][1]) / b.dt)


@pytest.mark.parametrize(("cls", "fragment"), [(Raising, "raised RuntimeError: coil table missing"),
                                               (Nan, "returned a non-finite current")])
def test_a_failing_law_is_a_fault_not_a_crash(cls: type[Recording], fragment: str) -> None:
    b = _bench(f"{HERE}:{cls.__name__}")
    b.levitate()
    b.run_until(1.0)
    assert b.controller.state is State.FAULT
    reason = b.controller.supervisor.fault_reason or ""
    assert f"{HERE}:{cls.__name__}" in reason and fragment in reason, reason
    assert [w for w, _ in cls.calls if w != "step"] == ["lift", "fault"]
    assert b.node.last_output is not None and not np.any(b.node.last_output.current_cmd_a)


def test_pose_control_is_refused_for_a_law_without_it() -> None:
    b = _bench(f"{HERE}:Recording")
    with pytest.raises(ControllerError, match="does not take it"):
        b.controller.set_pose_control(True)


def test_toy_pd_commands_what_the_shipped_pd_does(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(TOY))
    runs = {}
    for kind in ("pd", "toy_law.pd:DecentralisedPd"):
        b = _bench(kind)
        b.levitate()
        b.run_until(1.5)
        assert b.controller.state is State.LEVITATING
        runs[kind] = b.trace
    n = runs["pd"].length
    ref, law = runs["pd"].current_cmd[:n], runs["toy_law.pd:DecentralisedPd"].current_cmd[:n]
    assert float(np.max(ref)) > 1.0
    # (the same PD, written apart: its filter coefficient and sums round differently)
    np.testing.assert_allclose(law, ref, rtol=0, atol=1e-6)
    sys.modules.pop("toy_law.pd", None)
