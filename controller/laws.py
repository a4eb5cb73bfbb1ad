"""Control laws by name: the shipped kinds and a tray control law from the user's own package.

The seam (docs/control-laws.md): a *control law* is the part of the tray controller between the sensed,
validated gaps and the commanded coil currents. Everything else is the bench's and applies to every
law: the supervisor (lift, travel, land, fault), the gap reference and the coil scale of its ramps, the
active set at the plate edges, the sensor plausibility gate and its masking, the virtual sensors, the
estimator, the instability trip, the position and sensor-count watchdogs, the current limits and the
command delay line. A law receives one :class:`LawInput` per period while the loop is on and returns the
20 coil currents [A]; :meth:`ControlLaw.reset` marks its lifecycle (lift, fault, land).

Selected by ``controller.kind``:

* a shipped kind (:data:`SHIPPED_KINDS`: ``pd``, ``proposed``, ``pose``, ``pose-qp``,
  ``local-integrators``). These run on the controller's compiled fast path (``controller.kernels``),
  not through this protocol (bit-for-bit the behaviour the MIL = SIL and kernel = reference tests hold);
* the name of an entry point in the group :data:`ENTRY_POINT_GROUP` (``maglev_bench.control_laws``) of
  an installed distribution, whose object is the law's class (or any factory taking a
  :class:`LawSetup`);
* ``"package.module:Class"``: imported from the Python path.

This module is light (no numba, no numpy at import): the configuration validates ``controller.kind``
with :func:`kind_problem` at the edge.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata as md
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from controller.statemachine import State

    FloatArray = npt.NDArray[np.float64]
    BoolArray = npt.NDArray[np.bool_]

ENTRY_POINT_GROUP = "maglev_bench.control_laws"
SHIPPED_KINDS: tuple[str, ...] = ("pd", "proposed", "pose", "pose-qp", "local-integrators")
"""The kinds of ``controller.tray_controller.KINDS`` (a test holds the two equal)."""
MODEL_KINDS = SHIPPED_KINDS
_TARGET = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")
RESET_WHY = ("lift", "fault", "land")


class LawError(ValueError):
    """A control law that cannot be found or loaded (the message says what was expected)."""


@dataclass(frozen=True)
class LawSetup:
    """What a law is constructed with (once, when the controller process starts): the rig as the
    controller knows it and the bench's PD gains (which a law may use as its defaults)."""

    n_magnets: int
    magnet_x_m: tuple[float, ...]       # along the track, tray frame [m] (magnets 0..n/2-1 left, then right)
    magnet_y_m: tuple[float, ...]       # across [m] (+ left)
    dt_s: float                         # control period [s]
    mass_kg: float                      # the tray as modelled (no load)
    k_mag: float                        # force = k_mag (i / gap)^2 [N m^2 / A^2]
    gap_nom_m: float
    gap_landed_m: float
    current_max_a: float
    kp_a_per_m: float                   # controller.kp_a_per_m
    kd_a_s_per_m: float                 # controller.kd_a_s_per_m
    derivative_cutoff_hz: float         # controller.derivative_cutoff_hz
    delay_samples: int                  # control.delay_samples: periods between command and effect


@dataclass(frozen=True)
class LawInput:
    """One control period, while the loop is on (LIFTING, LEVITATING, TRAVELLING, LANDING). Arrays are
    fresh copies (a law may keep them)."""

    t: float                 # bench time [s]
    dt: float                # control period [s]
    gap_m: FloatArray        # (n,) gap readings [m]; NaN where ``valid`` is False
    valid: BoolArray         # (n,) a real, plausible reading of a magnet the bench energises
    active: BoolArray        # (n,) the magnets the bench energises (under the plate, with a real or predicted gap)
    x_m: float               # tray position x_cg [m] (the last valid one while the encoder is out)
    x_valid: bool            # the position encoder's reading is valid this period
    state: State             # the supervisor's state
    gap_ref_m: float         # the supervisor's gap reference [m] (ramps on lift and land)
    pose_control: bool       # the operator's pose-control flag (``cmd pose on``)
    estimate: FloatArray     # (6,) the bench's estimate [heave m, rate, roll rad, rate, pitch rad, rate]


@runtime_checkable
class ControlLaw(Protocol):
    """A tray control law. The class (or factory) is called with a :class:`LawSetup`."""

    def reset(self, t: float, why: str) -> None:
        """``why`` = ``"lift"``: before the first period of a lift (clear all state); ``"fault"``: the
        loop went off by a fault (no more periods until the next lift); ``"land"``: a landing completed."""

    def step(self, inp: LawInput) -> Any:
        """The (n,) coil currents [A] for this period (array-like of floats)."""


@dataclass(frozen=True)
class LawRef:
    """A plugin law as resolved: where it came from (for the record) and its factory."""

    kind: str                           # as configured
    target: str                         # "module:Class"
    distribution: str | None            # the installed distribution that provides it, if any
    version: str | None
    factory: Callable[[LawSetup], Any]
    model_kind: str                     # the shipped kind whose linear model the bench's checks use
    pose_control: bool                  # whether the law accepts ``cmd pose on``

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "plugin": True, "target": self.target, "distribution": self.distribution,
                "version": self.version, "model_kind": self.model_kind}


def _entry_points() -> dict[str, md.EntryPoint]:
    return {ep.name: ep for ep in md.entry_points(group=ENTRY_POINT_GROUP)}


def known_kinds() -> tuple[str, ...]:
    """The shipped kinds and the names of the installed entry points (sorted)."""
    return (*SHIPPED_KINDS, *sorted(n for n in _entry_points() if n not in SHIPPED_KINDS))


def _expected(kind: str = "") -> str:
    known = known_kinds()
    close = difflib.get_close_matches(kind, known, n=1) if kind else []
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return (f"one of {', '.join(repr(k) for k in known)} (the shipped kinds, then the entry points of group "
            f"{ENTRY_POINT_GROUP!r}), or 'package.module:Class' importable from the Python path{hint}")


def _distribution_of(module: str) -> tuple[str | None, str | None]:
    top = module.split(".")[0]
    names = md.packages_distributions().get(top, [])
    if not names:
        return None, None
    try:
        return names[0], md.version(names[0])
    except md.PackageNotFoundError:
        return names[0], None


def _load_target(target: str) -> Any:
    module, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module)
    except Exception as exc:
        raise LawError(f"cannot import module {module!r}: {type(exc).__name__}: {exc}") from exc
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise LawError(f"module {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def resolve(kind: str) -> LawRef:
    """The plugin law ``kind`` names (an entry point or ``module:Class``); LawError naming what was
    expected otherwise (a shipped kind is not a plugin: see :func:`is_shipped`)."""
    if kind in SHIPPED_KINDS:
        raise LawError(f"controller kind {kind!r} is shipped, not a plugin law")
    eps = _entry_points()
    dist: str | None = None
    version: str | None = None
    if kind in eps:
        ep = eps[kind]
        target = ep.value.replace(" ", "")
        try:
            obj = ep.load()
        except Exception as exc:
            raise LawError(f"controller.kind {kind!r}: entry point {target!r} does not load: "
                           f"{type(exc).__name__}: {exc}") from exc
        if ep.dist is not None:
            dist, version = ep.dist.name, ep.dist.version
    elif _TARGET.fullmatch(kind):
        target = kind
        try:
            obj = _load_target(kind)
        except LawError as exc:
            raise LawError(f"controller.kind {kind!r}: {exc}; expected {_expected()}") from exc
        dist, version = _distribution_of(kind.split(":")[0])
    else:
        raise LawError(f"controller.kind {kind!r} is unknown; expected {_expected(kind)}")
    missing = [name for name in ("reset", "step") if not callable(getattr(obj, name, None))]
    if not callable(obj) or missing:
        raise LawError(f"controller.kind {kind!r}: {target} is not a control law (a class with reset(t, why) and "
                       f"step(inp); missing {', '.join(missing) or 'a constructor'}; see docs/control-laws.md)")
    model = getattr(obj, "model_kind", "pd")
    if model not in MODEL_KINDS:
        raise LawError(f"controller.kind {kind!r}: {target}.model_kind = {model!r}; expected one of {MODEL_KINDS}")
    return LawRef(kind=kind, target=target, distribution=dist, version=version, factory=obj, model_kind=model,
                  pose_control=bool(getattr(obj, "pose_control", False)))


def is_shipped(kind: str) -> bool:
    return kind in SHIPPED_KINDS


def kind_problem(kind: str) -> str | None:
    """What is wrong with ``controller.kind`` (None: a shipped kind or a loadable plugin law)."""
    if is_shipped(kind):
        return None
    try:
        resolve(kind)
    except LawError as exc:
        return str(exc).removeprefix(f"controller.kind {kind!r}").lstrip(": ").strip() or str(exc)
    return None


def model_kind(kind: str) -> str:
    """The shipped kind whose linear model the bench's model-based checks use for ``kind`` (the stability
    check before energising, the instability trip's envelope, the procedures' limits): the kind itself,
    or a plugin law's ``model_kind`` class attribute (default ``"pd"``)."""
    return kind if is_shipped(kind) else resolve(kind).model_kind


def describe(kind: str) -> dict[str, Any]:
    """The controller under test, for the record: ``{"kind": ..., "plugin": False}`` for a shipped kind,
    else with its ``module:Class`` target, distribution and version."""
    if is_shipped(kind):
        return {"kind": kind, "plugin": False}
    return resolve(kind).describe()
