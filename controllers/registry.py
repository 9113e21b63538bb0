"""Every controller by name: the one registry of ``cavftc eval``, ``safety``, ``uncertainty``, ``reproduce``,
``run`` and the learning curve.

``make_controller(name, **params)`` builds a fresh controller; ``params`` are its constructor's keyword
arguments (``make_controller("ftc", window=8.0)``), checked against the signature, so a misspelt one fails
with the names there are.  ``nominal`` is ``None``: :func:`cavenv.rollout` runs Delta r = 0 without a
controller call (:class:`~cavftc.controllers.nominal.NominalController` is the same law as an object).
The optional-dependency ones (OSQP for ``cbf_qp``) are imported on first use.

=====================  ==================================================================================
name                   controller
=====================  ==================================================================================
``nominal``            none: Delta r = 0, every vehicle tracks r*
``ftc``                :class:`~cavftc.controllers.collaborative_ftc.CollaborativeFTC` (constrained)
``ftc_paper``          its ``paper`` variant, (17) as published
``local``              :class:`~cavftc.controllers.baselines.LocalAccommodation`
``fixed_theta``        :class:`~cavftc.controllers.baselines.FixedTheta`
``oracle_ftc``         :class:`~cavftc.controllers.baselines.OracleFTC` (true fault and onset)
``cbf_qp``             :class:`~cavftc.controllers.cbf_qp.CBFSafetyFilter` on Delta r = 0
``oracle_brake``       :class:`~cavftc.controllers.oracle_brake.OracleBrake` (the bound of unavoidable
                       collisions)
``learned``            the shipped policy, :meth:`~cavftc.controllers.learned.LearnedPolicy.shipped`
``learned_ppo``        the PPO policy (:data:`~cavftc.controllers.learned.PPO_POLICY`): PPO from a clone of the
                       CBF-QP, both on the env's observation of ``cavftc_v1`` (``configs/train/default.yaml``)
``learned_ppo_*``      its ablations (``configs/train/ablation_*.yaml``): ``no_cloning`` (PPO from a fresh
                       network), ``equal_blame`` (the car hit pays as much as the one that caused the collision),
                       ``no_route_features`` (the clone and PPO on the observation of ``cavftc_v0``)
``learned_shielded``   the shipped policy under the CBF-QP filter (its Delta r filtered as the nominal's)
=====================  ==================================================================================
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Any

from cavenv.controller import Controller

# name -> (module of this package, class, keyword arguments the name fixes): the controllers a class builds
_CLASSES: dict[str, tuple[str, str, dict[str, Any]]] = {
    "ftc": ("collaborative_ftc", "CollaborativeFTC", {}),
    "ftc_paper": ("collaborative_ftc", "CollaborativeFTC", {"variant": "paper"}),
    "local": ("baselines", "LocalAccommodation", {}),
    "fixed_theta": ("baselines", "FixedTheta", {}),
    "oracle_ftc": ("baselines", "OracleFTC", {}),
    "cbf_qp": ("cbf_qp", "CBFSafetyFilter", {}),
    "oracle_brake": ("oracle_brake", "OracleBrake", {}),
    "learned_shielded": ("cbf_qp", "CBFSafetyFilter", {"nominal": None}),  # its nominal: the shipped policy
}


def _class(name: str) -> type:
    module, cls, _ = _CLASSES[name]
    return getattr(importlib.import_module(f"{__package__}.{module}"), cls)


def _built(name: str) -> Callable[..., Controller]:
    """The factory of a name of :data:`_CLASSES`: its class with the fixed arguments and the caller's."""
    def factory(**params: Any) -> Controller:
        return _class(name)(**_CLASSES[name][2], **params)
    return factory


def _learned_shielded(**params: Any) -> Controller:
    from .learned import LearnedPolicy

    shield = _class("learned_shielded")(nominal=LearnedPolicy.shipped(), **params)
    shield.name = "learned_shielded"
    return shield


def _learned() -> Controller:
    from .learned import LearnedPolicy

    return LearnedPolicy.shipped()


# the PPO policies by name: their files in controllers/policies/
PPO_FILES = {"learned_ppo": "ppo_default.npz", "learned_ppo_no_cloning": "ppo_no_cloning.npz",
             "learned_ppo_equal_blame": "ppo_equal_blame.npz",
             "learned_ppo_no_route_features": "ppo_no_route_features.npz"}


def _ppo_policy(name: str) -> Callable[[], Controller]:
    def factory() -> Controller:
        from .learned import PPO_POLICY, LearnedPolicy

        policy = LearnedPolicy.load(PPO_POLICY.with_name(PPO_FILES[name]))
        policy.name = name
        return policy
    return factory


def _nominal() -> None:
    return None


# name -> factory taking the controller's keyword parameters.  Sweep workers (spawned) look controllers up by
# name in their own import of this module: one added at run time (a test's stand-in) is seen only by cells
# that run in this process (workers=1); register new controllers here.
FACTORIES: dict[str, Callable[..., Controller | None]] = {
    "nominal": _nominal, **{name: _built(name) for name in _CLASSES if name != "learned_shielded"},
    "learned_shielded": _learned_shielded, "learned": _learned, **{name: _ppo_policy(name) for name in PPO_FILES}}


def controller_names() -> list[str]:
    """The registered names, sorted."""
    return sorted(FACTORIES)


def controller_parameters(name: str) -> list[str]:
    """The keyword parameters ``make_controller(name, ...)`` takes: those of its class's constructor (through
    the ``**kwargs`` a subclass forwards), less the ones the name fixes; none for ``nominal`` and the policies."""
    _check_name(name)
    if name not in _CLASSES:
        return []
    names: list[str] = []
    for klass in _class(name).__mro__[:-1]:  # the constructors a **kwargs forwards to, up to object's
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters.values()
        names += [p.name for p in params if p.name != "self" and p.name not in names
                  and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return [p for p in names if p not in _CLASSES[name][2]]


def make_controller(name: str, **params: Any) -> Controller | None:
    """A new controller of the registered ``name`` with constructor ``params`` (None for ``nominal``).

    :raises ValueError: an unknown name, or a parameter the controller does not take (the message lists
        the names or the parameters there are); the constructor's own checks raise as they do."""
    _check_name(name)
    if params:
        allowed = controller_parameters(name)
        unknown = sorted(set(params) - set(allowed))
        if unknown:
            takes = f"it takes {', '.join(allowed)}" if allowed else "it takes none"
            raise ValueError(f"controller {name!r}: unknown parameter(s) {', '.join(unknown)}; {takes}")
    return FACTORIES[name](**params)


def _check_name(name: str) -> None:
    if name not in FACTORIES:
        raise ValueError(f"controller: {name!r} is not one of {controller_names()}")
