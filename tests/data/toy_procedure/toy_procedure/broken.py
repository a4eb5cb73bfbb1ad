"""Entry points that do not give a usable procedure (tests/procedures/test_plugin_procedures.py only)."""

from procedures import Procedure

NOT_A_PROCEDURE = 3
WRONG_NAME = Procedure(name="other-name", module="toy_procedure.hover", summary="x", keys=())
BAD_KEY = Procedure(name="bad-key", module="toy_procedure.hover", summary="x", keys=("levitation.nope",))
