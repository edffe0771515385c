"""Every teacher hyperparameter has a type and a range, checked before a teacher exists."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teacher_service.teachers import Prior, make_teacher
from teacher_service.teachers.factory import TEACHER_NAMES, teacher_hyperparameters
from teacher_service.teachers.hyperparameters import HYPERPARAMETERS, check_hyperparameters

LOW, HIGH = [0.0, 0.0], [1.0, 1.0]


def _build(name: str, **hyperparameters: object) -> object:
    prior = _prior() if name.startswith(("in-", "again-")) else None
    return make_teacher(name, LOW, HIGH, 1, (0.0, 1.0), prior=prior, **hyperparameters)


def _prior() -> Prior:
    teacher = make_teacher("alp-gmm", LOW, HIGH, 3, (0.0, 1.0), fit_rate=50)
    rng = np.random.default_rng(0)
    for _ in range(120):
        task = teacher.sample_task()
        teacher.update(task, float(rng.random()))
    prior = teacher.export_prior()
    assert prior.gmms, "the prior used by these tests must hold GMMs"
    return prior


def test_every_hyperparameter_of_every_teacher_is_declared_and_its_default_passes() -> None:
    for name in TEACHER_NAMES:
        defaults = teacher_hyperparameters(name)
        missing = sorted(set(defaults) - set(HYPERPARAMETERS))
        assert not missing, f"{name}: no declared type/range for {missing}"
        assert check_hyperparameters(defaults, dim=2) == defaults


@pytest.mark.parametrize(
    ("name", "hyperparameters", "expected"),
    [
        # Text and flags where numbers belong, numbers where flags belong.
        ("alp-gmm", {"fit_rate": "300"}, r"fit_rate must be an integer in \[1, "),
        ("alp-gmm", {"fit_rate": True}, "fit_rate must be an integer"),
        ("alp-gmm", {"random_bootstrap": "no"}, "random_bootstrap must be true or false"),
        ("alp-gmm", {"random_bootstrap": 0.5}, "random_bootstrap must be true or false"),
        ("alp-gmm", {"rho": "0.1"}, r"rho must be a probability in \[0, 1\]"),
        # Non-finite values.
        ("alp-gmm", {"fit_rate": math.inf}, "fit_rate must be an integer"),
        ("alp-gmm", {"em_max_iter": math.inf}, "em_max_iter must be an integer"),
        ("alp-gmm", {"rho": math.nan}, "rho must be a probability"),
        ("oracle", {"n_steps": math.inf}, "n_steps must be an integer"),
        ("oracle", {"variance": math.inf}, "variance must be a finite number"),
        ("oracle", {"reward_threshold": math.nan}, "reward_threshold must be a finite number"),
        ("oracle", {"easy_corner": [math.nan, 0.04]}, "easy_corner must be a list of numbers"),
        ("oracle", {"hard_corner": [math.inf, 0.0]}, "hard_corner must be a list of numbers"),
        ("oracle", {"easy_corner": [0.5]}, "one per task dimension"),
        ("oracle", {"easy_corner": "ab"}, "easy_corner must be a list"),
        # Out of range, including the ones that cost a refit seconds and gigabytes.
        ("alp-gmm", {"max_components": 300, "fit_rate": 1000}, r"max_components .*\[1, 50\]"),
        ("alp-gmm", {"em_max_iter": 10**6}, r"em_max_iter must be an integer in \[1, 1,000\]"),
        ("alp-gmm", {"min_components": 1}, "min_components"),
        ("alp-gmm", {"min_components": 9, "max_components": 4}, "must not exceed"),
        ("alp-gmm", {"gmm_backend": "torch"}, "unknown GMM backend 'torch' for hyperparameter"),
        ("oracle", {"variance": 0.0}, r"variance must be a finite number in \(0, inf\)"),
        ("oracle", {"window": 10**7}, "window must be an integer in"),
        ("in-r", {"reward_window": 0}, "reward_window"),
        ("in-r", {"delta_lp": 2.0}, r"delta_lp must be an ALP threshold in \[0, 1\]"),
        ("again-r", {"rho_low": -0.1}, "rho_low must be a probability"),
        ("again-r", {"stop_at_end": 1}, "stop_at_end must be true or false"),
    ],
)
def test_bad_values_are_refused_naming_the_hyperparameter(
    name: str, hyperparameters: dict, expected: str
) -> None:
    with pytest.raises(ValueError, match=expected):
        _build(name, **hyperparameters)


def test_numbers_from_other_languages_are_taken_in_their_canonical_type() -> None:
    # A client may send an integer as a double, or a float as an integer.
    checked = check_hyperparameters(
        {"fit_rate": 300.0, "rho": 0, "easy_corner": [0, 1.0], "std": None}, dim=2
    )
    assert checked == {"fit_rate": 300, "rho": 0.0, "easy_corner": [0.0, 1.0], "std": None}
    assert type(checked["fit_rate"]) is int and type(checked["rho"]) is float
    with pytest.raises(ValueError, match="fit_rate must be an integer"):
        check_hyperparameters({"fit_rate": 300.5}, dim=2)
    teacher = _build("alp-gmm", fit_rate=300.0)
    assert teacher.fit_rate == 300  # type: ignore[attr-defined]


def test_an_error_does_not_repeat_a_huge_value() -> None:
    with pytest.raises(ValueError) as info:
        _build("alp-gmm", gmm_backend="x" * 10_000)
    assert len(str(info.value)) < 300


def test_a_task_box_whose_width_overflows_is_refused() -> None:
    with pytest.raises(ValueError, match="too wide"):
        make_teacher("random", [-1.7e308, 0.0], [1.7e308, 1.0], 1, (0.0, 1.0))
    with pytest.raises(ValueError, match="reward_range is too wide"):
        make_teacher("random", LOW, HIGH, 1, (-1.7e308, 1.7e308))


@pytest.mark.parametrize(
    ("damage", "expected"),
    [
        (lambda g: g.__setitem__("weights", [-1.0, *g["weights"][1:]]), "weights must be >= 0"),
        (lambda g: g.__setitem__("weights", [0.0] * len(g["weights"])), "not all 0"),
        (lambda g: g["means"][0].__setitem__(0, math.nan), "means must be finite"),
        (lambda g: g["covariances"][0][0].__setitem__(0, math.inf), "covariances must be finite"),
    ],
)
def test_priors_with_broken_gaussians_are_refused(damage: object, expected: str) -> None:
    # Broken numbers can only come in through a prior's JSON form, which Prior.from_dict
    # parses once: a Prior is valid by construction.
    data = _prior().to_dict()
    damage(data["gmms"][0])  # type: ignore[operator]
    with pytest.raises(ValueError, match=expected):
        Prior.from_dict(data)
