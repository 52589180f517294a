"""The adaptive input of eq. (7), U = U* + U_a: L1-DRAC's U_L1, or your own controller's in its place.

The closed loop (:func:`drsil_mj.rollout.rollout`) runs an augmentation beside the plant, once per control
step dt, with the planner's reference U* held over the planner period:

    U_a = aug.input()              # held over the coming control step
    x+  = plant.step(U* + U_a)     # the plant's LQR loop tracks the augmented reference
    aug.update(x+, U*)             # what the augmentation learns from that step

An augmentation is built by its factory, ``factory(model, n, plant)``, for n rows of the plant (a class whose
``__init__`` takes those three is a factory): ``model`` the nominal UAVModel (A_mu, B_c, the Euler A, B of
eq. 2, dt), ``plant`` the plant it runs beside (the LinearPlant, which also offers its one-step nominal model
``plant.nominal_step(x, U)``; on the rigid body a lane's MujocoPlant, or the whole plant, see ``rowwise``).
It is an object with

* ``reset(x0, mask=None)``: start from the (n, 12) states x0; with a boolean (n,) ``mask``, restart only
  those rows (the closed loop puts diverged rollouts back to x0 and says so, mid-run);
* ``input() -> (n, 4)``: U_a for the coming control step (the closed loop copies it);
* ``update(x_next, U_star)``: after the step, the measured (n, 12) state ``x_next`` and the planner's (n, 4)
  reference ``U_star`` (the input applied was U_star + the last ``input()``). What it returns, an (n, 12)
  array, is recorded as the trajectory's ``predictor_error`` (L1-DRAC's X_hat - X); a return of None
  records NaN.

What it is given (x0, mask, x_next, U_star) are its own copies, to keep or change at will: the closed loop's
record and reference are never exposed to it.

The signatures are checked when the augmentation is built, before the loop. The trajectory records every
step's U_a as ``u_l1``, whichever augmentation ran, and its name as ``augmentation``; a non-finite U_a on a
rollout that had not diverged gives an :class:`~drsil_mj.rollout.AugmentationOutputWarning` (the rollout is
flagged diverged). A factory that declares ``rowwise = True`` (an attribute of the factory, e.g. of the class,
or of the function that a ``functools.partial`` wraps: row i's input depends on row i alone, as L1-DRAC's does)
lets the MuJoCo plant run its lanes with a row-wise planner: the factory is then called once per lane, with
that lane's rows and its plant. Without it the closed loop is one loop over all rows, and the factory is called
once.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, Optional, Protocol, runtime_checkable

import numpy as np

from ..config import ConfigError

__all__ = ["Augmentation", "AugmentationError", "AugmentationFactory", "l1_drac", "resolve", "from_spec", "build",
           "name", "rowwise"]

_MEMBERS = ("reset", "input", "update")


class AugmentationError(TypeError, ValueError):
    """An augmentation (or its factory) that does not meet the contract: a wrong signature, a missing member, an
    input or a predictor error of the wrong shape. A TypeError and a ValueError both, as such mistakes are."""


@runtime_checkable
class Augmentation(Protocol):
    """What the closed loop calls of an augmentation (module docstring)."""

    def reset(self, x0: np.ndarray, mask: Optional[np.ndarray] = None) -> None:
        """Start from x0 (n, 12); with ``mask`` (n,), restart only those rows."""
        ...

    def input(self) -> np.ndarray:
        """U_a (n, 4), held over the coming control step."""
        ...

    def update(self, x_next: np.ndarray, U_star: np.ndarray) -> Any:
        """Learn from the step just taken; return the (n, 12) array to record as predictor_error, or None."""
        ...


AugmentationFactory = Callable[[Any, int, Any], Augmentation]


class _L1Factory:
    """L1-DRAC's factory for one L1Config (row-wise: one L1DRAC per lane)."""

    rowwise = True

    def __init__(self, config: Any) -> None:
        self.config = config

    def __call__(self, model: Any, n: int, plant: Any) -> Augmentation:
        from .l1_drac import L1DRAC

        return L1DRAC(model, self.config, n, plant=plant)


def l1_drac(config: Any = None) -> AugmentationFactory:
    """The factory of L1-DRAC with ``config`` (an L1Config; None: the paper's defaults): ``l1=config``."""
    from .l1_drac import L1DRAC, L1Config

    config = L1Config() if config is None else config
    if not isinstance(config, L1Config):
        hint = ("" if not callable(config) else ": pass l1=L1Config(...)" if config is L1DRAC
                else ": your own controller's factory goes in augmentation=")
        raise ConfigError(f"l1 must be an L1Config or None, got {type(config).__name__}{hint}")
    return _L1Factory(config)


def resolve(l1: Any, augmentation: Optional[AugmentationFactory]) -> Optional[AugmentationFactory]:
    """The factory that a rollout's ``l1=`` or ``augmentation=`` names (at most one of them), or None."""
    from .l1_drac import L1DRAC

    if l1 is not None and augmentation is not None:
        raise ConfigError("pass l1= (L1-DRAC) or augmentation= (your own controller's factory), not both: they "
                          "fill the same slot U_a of U = U* + U_a")
    if l1 is not None:
        return l1_drac(l1)
    if augmentation is None:
        return None
    if augmentation is L1DRAC:
        raise AugmentationError("augmentation=L1DRAC: L1-DRAC takes its L1Config, so pass l1=L1Config(...) (or "
                                "augmentation=drsil_mj.control.augmentation.l1_drac(L1Config(...)))")
    instance = not isinstance(augmentation, type) and isinstance(augmentation, Augmentation)
    if not callable(augmentation) or instance:
        raise AugmentationError("augmentation must be a factory, augmentation(model, n, plant) -> an object with "
                                f"{', '.join(_MEMBERS)} (e.g. the class itself), got {type(augmentation).__name__}"
                                + (" (an instance: pass its class, or a function that builds one for the n rows it "
                                   "is given)" if instance else ""))
    _check_call(augmentation, (None, 1, None), "the augmentation factory", "factory(model, n, plant)")
    missing = _missing(augmentation) if isinstance(augmentation, type) else []  # a class's members: known already
    if missing:
        raise AugmentationError(f"the augmentation class {name(augmentation)} lacks {', '.join(missing)} "
                                "(drsil_mj.control.augmentation)")
    return augmentation


def from_spec(spec: str, flag: str, search: Any = None, l1_hint: Optional[str] = None) -> AugmentationFactory:
    """The factory that ``MODULE:NAME`` / ``FILE.py:NAME`` names (drsil_mj.user_code), checked as :func:`resolve`
    checks it; a ConfigError naming ``flag`` and the spec otherwise. ``l1_hint`` answers a spec that names
    L1DRAC itself (e.g. the command line's "use --l1")."""
    from ..user_code import import_spec
    from .l1_drac import L1DRAC

    factory = import_spec(spec, flag, search)
    if factory is L1DRAC and l1_hint is not None:
        raise ConfigError(f"{flag} names L1-DRAC itself: {l1_hint}")
    try:
        return resolve(None, factory)
    except AugmentationError as e:
        raise ConfigError(f"{flag} {spec}: {e}") from e


def _missing(obj: Any) -> list[str]:
    """The members of the contract that ``obj`` (an augmentation, or its class) lacks."""
    return [m for m in _MEMBERS if not callable(getattr(obj, m, None))]


def _unwrapped(factory: Any) -> Any:
    """The function that a (nest of) functools.partial wraps; the factory itself otherwise."""
    import functools

    while isinstance(factory, functools.partial):
        factory = factory.func
    return factory


def rowwise(factory: AugmentationFactory) -> bool:
    """Whether the factory declares its augmentation row-wise (module docstring), through any functools.partial."""
    return bool(getattr(_unwrapped(factory), "rowwise", False))


def name(factory: AugmentationFactory) -> str:
    """What a trajectory records of the augmentation that ran: "L1-DRAC", or the factory's module.qualname
    (of the function a functools.partial wraps)."""
    if isinstance(factory, _L1Factory):
        return "L1-DRAC"
    factory = _unwrapped(factory)
    qualname = getattr(factory, "__qualname__", None) or type(factory).__qualname__
    module = getattr(factory, "__module__", None) or type(factory).__module__
    return qualname if module in (None, "__main__", "builtins") else f"{module}.{qualname}"


def _check_call(fn: Any, args: tuple, what: str, expected: str) -> None:
    """An AugmentationError naming ``expected`` if ``fn`` cannot be called with ``args`` (where its signature is
    known)."""
    try:
        signature = inspect.signature(fn)
    except (TypeError, ValueError):  # a builtin or an object whose signature Python cannot tell: called as is
        return
    try:
        signature.bind(*args)
    except TypeError as e:
        raise AugmentationError(f"{what} must be callable as {expected} (drsil_mj.control.augmentation): "
                                f"{e}") from None


def build(factory: AugmentationFactory, model: Any, n: int, plant: Any) -> Augmentation:
    """The factory's augmentation for n rows of ``plant``; a user's is checked and wrapped (:class:`_Checked`)."""
    aug = factory(model, n, plant)
    if isinstance(factory, _L1Factory):
        return aug
    label = f"the augmentation {type(aug).__name__}"
    missing = _missing(aug)
    if missing:
        raise AugmentationError(f"the augmentation factory {name(factory)} built a {type(aug).__name__}, which "
                                f"lacks {', '.join(missing)} (drsil_mj.control.augmentation)")
    for args in ((None,), (None, None)):  # reset(x0) first, reset(x0, mask) after a divergence
        _check_call(aug.reset, args, f"{label}'s reset", "reset(x0, mask=None)")
    _check_call(aug.input, (), f"{label}'s input", "input()")
    _check_call(aug.update, (None, None), f"{label}'s update", "update(x_next, U_star)")
    return _Checked(aug, n)


class _Checked:
    """A user's augmentation as the closed loop uses it: its input's shape checked, what it is given its own copy
    (x_next is a view of the record and, on the linear plant's general path, the plant's state; U_star the loop's
    reference: a write into either would change the results silently), its update's return recorded."""

    def __init__(self, aug: Augmentation, n: int) -> None:
        self.aug, self.n = aug, n

    def reset(self, x0: np.ndarray, mask: Optional[np.ndarray] = None) -> None:
        self.aug.reset(x0.copy()) if mask is None else self.aug.reset(x0.copy(), mask.copy())

    def input(self) -> np.ndarray:
        u = np.asarray(self.aug.input(), dtype=float)
        if u.shape != (self.n, 4):
            raise AugmentationError(f"the augmentation's input() returned shape {u.shape}, expected ({self.n}, 4): "
                                    f"one row per row it was built for (factory(model, n, plant) with n = {self.n})")
        return u

    def update(self, x_next: np.ndarray, U_star: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        err = self.aug.update(x_next.copy(), U_star.copy())
        dest = np.empty((self.n, 12)) if out is None else out
        if err is None:
            dest[...] = np.nan
        else:
            err = np.asarray(err, dtype=float)
            if err.shape != (self.n, 12):
                raise AugmentationError(f"the augmentation's update() returned shape {err.shape}, expected "
                                        f"({self.n}, 12) (recorded as predictor_error) or None")
            dest[...] = err
        return dest
