"""A procedure of one's own (docs/procedures.md, "Procedures of your own"): declared here, light to import,
its phases in :mod:`toy_procedure.hover` (imported only when a run asks for them)."""

from procedures import Procedure

HOVER_HOLD = Procedure(
    name="hover-hold", module="toy_procedure.hover",
    summary="lift to 5 mm, hold for levitation.hold_s: the hover gap and its drift over the hold, then land",
    keys=("levitation.lift_s", "levitation.hold_s", "controller.kind"),
    defaults={"levitation.hold_s": 2.0},
)
