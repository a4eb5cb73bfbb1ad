"""The bench's base error, in a module of its own so that the parts of the bench the orchestrator uses
(the command plane, the controller hosts) can name it without importing the orchestrator."""

from __future__ import annotations


class BenchError(RuntimeError):
    """The CAN bench could not do what was asked (the message says what and why)."""
