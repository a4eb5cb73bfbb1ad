"""A rig of one's own (docs/architecture.md, "Adding a rig"): a one-dimensional mass on a spring, held at a
set point by a PD force; declared here, light to import (no OpenHTF, no NumPy), its plug in
:mod:`toy_rig.plug` and its procedure's phases in :mod:`toy_rig.settle` (imported only when a run asks)."""

from bench.rigs import Rig
from procedures import Procedure

TOY = Rig(
    name="toy", title="toy", levels=("mil",),
    summary="a 1 kg mass on a 100 N/m spring, held at a set point by a PD force (the rig plugin example)",
    plug="toy_rig.plug:make_plug", trace_bytes_per_period=24,
)

SPRING_SETTLE = Procedure(
    name="spring-settle", module="toy_rig.settle", rig="toy",
    summary="step the set point of the mass on a spring by 10 mm: it settles within 1 s, without overshoot",
    keys=("control.rate_hz",),
    defaults={"rig": "toy", "level": "mil"},
)
