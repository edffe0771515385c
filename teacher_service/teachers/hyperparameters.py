"""The type and range of every teacher hyperparameter, checked before a teacher is built.

A value of the wrong kind (the text ``"300"`` for an integer, ``"no"`` or ``0.5`` for a
flag), a non-finite number or one outside its range would otherwise build a teacher that
fails later, on a refit or after a restart, or one whose refits cost seconds and hundreds
of megabytes (``max_components = 300``). :func:`check_hyperparameters` refuses such a value
with a ``ValueError`` that names the hyperparameter and its range; the service answers it
with INVALID_ARGUMENT.

Ranges are wide on purpose: they bound cost and rule out nonsense, not research. The
cost bounds: at most 50 mixture components per fit (each fit tries k = min..max, and its
cost grows with the square of k) and at most 1,000 EM iterations; windows and curriculum
lengths are bounded by memory (10**6 entries). ``fit_rate`` and the curriculum periods go
up to 10**9, so that a value beyond any run's length can switch a step off.

Every hyperparameter that a teacher in :data:`~teacher_service.teachers.factory.TEACHERS`
takes must have an entry here (a test checks it), so none is ever unchecked.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any, Literal

from teacher_service.errors import shown
from teacher_service.teachers.gmm_fit import GMM_BACKENDS

__all__ = ["HYPERPARAMETERS", "Hyperparameter", "check_hyperparameters"]

Kind = Literal["int", "float", "bool", "choice", "unit_point"]

_LONG = 10**9
"""Periods and counts that only need to fit a run's length."""
_MEMORY = 10**6
"""Windows and curriculum lengths the teacher holds in memory."""


@dataclass(frozen=True)
class Hyperparameter:
    """What one hyperparameter accepts."""

    kind: Kind
    """``int``, ``float``, ``bool``, ``choice`` (a name) or ``unit_point`` (one number in
    [0, 1] per task dimension)."""
    low: float = -math.inf
    """Smallest accepted value (ints and floats)."""
    high: float = math.inf
    """Largest accepted value (ints and floats)."""
    low_open: bool = False
    """``low`` itself is refused (for strictly positive values)."""
    choices: tuple[str, ...] = ()
    """The accepted names (choices)."""
    optional: bool = False
    """``None`` is accepted (and means "use the teacher's own rule")."""
    noun: str = ""
    """What the value is, for error messages (default: from the kind)."""

    def describe(self) -> str:
        """The accepted values, for error messages."""
        if self.kind == "bool":
            text = "true or false"
        elif self.kind == "choice":
            text = "one of " + ", ".join(repr(c) for c in self.choices)
        elif self.kind == "unit_point":
            text = "a list of numbers in [0, 1], one per task dimension"
        else:
            noun = self.noun or ("an integer" if self.kind == "int" else "a finite number")
            opening = "(" if self.low_open else "["
            closing = "]" if math.isfinite(self.high) else ")"
            text = f"{noun} in {opening}{_number(self.low)}, {_number(self.high)}{closing}"
        return f"{text} or unset" if self.optional else text

    def check(self, name: str, value: Any, dim: int) -> Any:
        """``value`` in its canonical Python type, or ``ValueError`` naming ``name``."""
        if value is None and self.optional:
            return None
        refused = ValueError(f"hyperparameter {name} must be {self.describe()}, got {shown(value)}")
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise refused
            return value
        if self.kind == "choice":
            if not isinstance(value, str) or value not in self.choices:
                raise ValueError(
                    f"unknown {self.noun or 'value'} {shown(value)} for hyperparameter "
                    f"{name}; choose one of: {', '.join(self.choices)}"
                )
            return value
        if self.kind == "unit_point":
            return _unit_point(value, dim, refused)
        number = _number_of(value, integral=self.kind == "int")
        if number is None or not self.low <= number <= self.high:
            raise refused
        if self.low_open and number == self.low:
            raise refused
        return number


def _number_of(value: Any, integral: bool) -> int | float | None:
    """A finite int (integral) or float from ``value``; None if it is not one."""
    if isinstance(value, bool) or not isinstance(value, Real):
        return None  # text, flags and everything else are not numbers
    number = float(value)
    if not math.isfinite(number):
        return None
    if not integral:
        return number
    if isinstance(value, Integral):
        return int(value)
    # A client in another language may send an integer as a double: 300.0 is 300.
    return int(number) if number.is_integer() else None


def _unit_point(value: Any, dim: int, refused: ValueError) -> list[float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise refused
    point = [_number_of(v, integral=False) for v in value]
    if len(point) != dim or any(v is None or not 0.0 <= v <= 1.0 for v in point):
        raise refused
    return [float(v) for v in point if v is not None]


def _number(value: float) -> str:
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:g}" if not float(value).is_integer() else f"{int(value):,}"


def _int(low: int, high: int = _LONG) -> Hyperparameter:
    return Hyperparameter("int", low=low, high=high)


def _probability() -> Hyperparameter:
    return Hyperparameter("float", low=0.0, high=1.0, noun="a probability")


_FLAG = Hyperparameter("bool")

HYPERPARAMETERS: dict[str, Hyperparameter] = {
    # ALP-GMM (and AGAIN's live ALP-GMM)
    "rho": _probability(),
    "fit_rate": _int(1),
    "min_components": _int(2, 50),
    "max_components": _int(1, 50),  # below min_components: refused by the pair check
    "random_bootstrap": _FLAG,
    "em_max_iter": _int(1, 1000),
    "gmm_backend": Hyperparameter("choice", choices=GMM_BACKENDS, noun="GMM backend"),
    # IN and AGAIN
    "delta_lp": Hyperparameter("float", low=0.0, high=1.0, noun="an ALP threshold"),
    "update_rate": _int(1),
    "reward_window": _int(1, _MEMORY),
    "advance_on_tie": _FLAG,
    "rho_low": _probability(),
    "stop_at_end": _FLAG,
    "stop_after": _int(1),
    "rho_after_stop": _probability(),
    # Classroom AGAIN (Meta-ACL)
    "k": _int(1, _MEMORY),
    "pretest_grid": _int(1, _MEMORY),  # the grid's size (points ** dim) is checked too
    "pretrain_episodes": _int(0),
    "restart_after_pretest": _FLAG,
    # Oracle
    "variance": Hyperparameter("float", low=0.0, low_open=True),
    "std": Hyperparameter("float", low=0.0, low_open=True, optional=True),
    "n_steps": _int(1, _MEMORY),
    "window": _int(1, _MEMORY),
    "reward_threshold": Hyperparameter("float"),
    "easy_corner": Hyperparameter("unit_point", optional=True),
    "hard_corner": Hyperparameter("unit_point", optional=True),
    # TeachMyAgent's ADR (docs/teachers-in-detail.md, "ADR")
    "step_size": Hyperparameter("float", low=0.0, low_open=True),
    "max_reward_threshold": Hyperparameter("float"),
    "min_reward_threshold": Hyperparameter("float"),  # above the max: refused by ADR
    "boundary_sampling_p": _probability(),
    "queue_len": _int(1, _MEMORY),
    "initial_point": Hyperparameter("unit_point", optional=True),
    "scale_reward": _FLAG,  # ADR, Covar-GMM, RIAC: TeachMyAgent's --scale_reward
    # TeachMyAgent's Covar-GMM (and rho, fit_rate, min/max_components, em_max_iter, ...)
    "nb_bootstrap": Hyperparameter("int", low=1, high=_LONG, optional=True),
    "absolute_lp": _FLAG,
    # TeachMyAgent's RIAC: a region holds up to max_region_size + 1 pairs, and each split
    # partitions them once per attempt
    "max_region_size": _int(2, 10_000),
    "alp_window_size": Hyperparameter("int", low=2, high=_MEMORY, optional=True),
    "nb_split_attempts": _int(1, 1_000),
    "min_region_size": Hyperparameter("int", low=0, high=_MEMORY, optional=True),
    "min_dims_range_ratio": Hyperparameter("float", low=0.0, high=1.0, noun="a fraction"),
    "discard_ratio": Hyperparameter("float", low=0.0, high=1.0, low_open=True, noun="a fraction"),
    # TeachMyAgent's Self-Paced (SPDL; docs/teachers-in-detail.md, "Self-Paced")
    "sp_update_frequency": _int(1),  # environment steps
    "sp_update_offset": _int(0),
    "alpha_offset": _int(0),  # updates
    "zeta": Hyperparameter("float", low=0.0),
    "max_kl": Hyperparameter("float", low=0.0, low_open=True, high=1e3),
    "std_lower_bound": Hyperparameter("float", low=0.0, low_open=True, optional=True),
    "kl_threshold": Hyperparameter("float", low=0.0, optional=True),
    "max_context_buffer_size": _int(1, 100_000),  # the service bounds it with the message
    "reset_contexts": _FLAG,
    "initial_mean": Hyperparameter("unit_point", optional=True),
    "initial_std": Hyperparameter("float", low=0.0, low_open=True, high=10.0, noun="a fraction"),
    "target_mean": Hyperparameter("unit_point", optional=True),
    "target_std": Hyperparameter("float", low=0.0, low_open=True, high=10.0, noun="a fraction"),
    "cg_iterations": _int(1, 1000),
    "cg_damping": Hyperparameter("float", low=0.0, high=1e6),
    "cg_residual_tol": Hyperparameter("float", low=0.0),
    "line_search_steps": _int(1, 1000),
    # TeachMyAgent's GoalGAN and Setter-Solver: an episode succeeds above this raw return
    "success_threshold": Hyperparameter("float"),
    # GoalGAN (docs/teachers-in-detail.md, "GoalGAN"); cost: the GAN's width and rounds
    "state_noise_level": Hyperparameter("float", low=0.0, high=1.0, noun="a fraction"),
    "success_distance_threshold": Hyperparameter("float", low=0.0, high=1.0, noun="a fraction"),
    "gg_update_size": _int(1, _MEMORY),
    "n_rollouts": _int(1, 1000),
    "goid_lb": _probability(),
    "goid_ub": _probability(),  # below goid_lb: refused by GoalGAN
    "p_old": _probability(),
    "use_pretrained_samples": _FLAG,
    "gan_train_iters": _int(1, 10_000),
    "gan_pretrain_iters": _int(1, 10_000),
    "gan_generator_hidden": _int(1, 1024),
    "gan_discriminator_hidden": _int(1, 1024),
    # Setter-Solver (docs/teachers-in-detail.md, "Setter-Solver"): its 18 coupling networks
    # hold ~108 * hidden**2 float64 weights, and Adam twice as many numbers again
    "ss_update_frequency": _int(1),  # episodes
    "setter_loss_noise_ub": Hyperparameter("float", low=0.0, high=1.0, noun="a fraction"),
    "setter_hidden_size": _int(1, 128),
}
"""Every teacher hyperparameter by name (the same name means the same thing everywhere)."""


def check_hyperparameters(values: Mapping[str, Any], dim: int) -> dict[str, Any]:
    """``values`` checked and in canonical types; ``dim`` is the task space's dimension.

    Names must already be known to the teacher (``make_teacher`` checks that first).
    """
    checked = {}
    for name, value in values.items():
        spec = HYPERPARAMETERS.get(name)
        if spec is None:
            raise ValueError(f"hyperparameter {name} has no declared type and range")
        checked[name] = spec.check(name, value, dim)
    low_k, high_k = checked.get("min_components"), checked.get("max_components")
    if low_k is not None and high_k is not None and low_k > high_k:
        raise ValueError(
            f"hyperparameter min_components ({low_k}) must not exceed max_components ({high_k})"
        )
    return checked
