"""The bench's errors, in a module of their own so that the parts of the bench the orchestrator uses
(the command plane, the controller hosts, the process set, the supervisor node) can name them without
importing the orchestrator (:mod:`bench.orchestrator` re-exports them)."""

from __future__ import annotations


class BenchError(RuntimeError):
    """The CAN bench could not do what was asked (the message says what and why)."""


class BenchStartError(BenchError):
    """A node did not come up."""


class BenchProcessError(BenchError):
    """A process of the bench died."""


class BenchRefused(BenchError):
    """The controller refused a request (e.g. levitate while already levitating); the message says why."""


class DiskFullError(BenchError):
    """The disk of the run directory is (nearly) full: the procedure is aborted while the landing and the
    final records still fit (the message says how much room is left and how much they need)."""


class ViewerError(RuntimeError):
    """The Rerun viewer could not be started (the message says why); :mod:`bench.recorder` raises it (here so
    that a command can name it without importing Rerun)."""
