"""What the dashboard reads of a teacher beyond its :class:`CurriculumState`.

The curriculum state says what a teacher samples from now; a page also shows where it
came from: the ALP-GMM refits so far (the history slider) and the IN list C with its
position (IN and AGAIN, the elder's curriculum of classroom-again). Both are read from
the teacher objects themselves, duck-typed and read-only, in the student's turn (the
caller holds it): this module is the one place that knows those attributes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from teacher_service.teachers import GaussianView
from teacher_service.teachers.base import gaussian_views

__all__ = ["Fit", "InList", "TeacherDetails", "details_of", "recorded_returns"]


@dataclass(frozen=True)
class Fit:
    """One ALP-GMM refit: the episode count it was fitted at and its Gaussians."""

    episode: int
    gaussians: tuple[GaussianView, ...]


@dataclass(frozen=True)
class InList:
    """The expert curriculum C of an IN/AGAIN teacher and where it stands in it."""

    gmms: tuple[tuple[GaussianView, ...], ...]
    thresholds: tuple[float, ...]
    """R: the first run's mean normalised return under each entry (IN-R's thresholds)."""
    index: int
    variant: str
    """``"p"`` (every entry pooled), ``"t"`` (by time) or ``"r"`` (by return)."""


@dataclass(frozen=True)
class TeacherDetails:
    fits: tuple[Fit, ...] = ()
    """ALP-GMM refits, oldest first: the teacher's own, or its live ALP-GMM's."""
    in_list: InList | None = None


def _alp_gmm(teacher: Any) -> Any:
    """The ALP-GMM that fits for ``teacher`` (itself, or its live part), or None."""
    if hasattr(teacher, "fits") and hasattr(teacher, "fit_rate"):
        return teacher
    return getattr(teacher, "alp_gmm", None)


def _curriculum(teacher: Any) -> Any:
    """The ExpertCurriculum of an IN/AGAIN teacher (or of a classroom-again's elder)."""
    expert = getattr(teacher, "expert", None)
    if expert is not None:
        teacher = expert
    return getattr(teacher, "curriculum", None)


def details_of(
    teacher: Any, max_fits: int = 0, known: dict[int, tuple[Any, Fit]] | None = None
) -> TeacherDetails:
    """The teacher's refits (the latest ``max_fits``; 0: all) and its IN list, if any.

    ``known`` (kept by the caller between calls) remembers the views of the mixtures seen
    before: a teacher's fitted mixtures never change, it only appends new ones."""
    fits: tuple[Fit, ...] = ()
    live = _alp_gmm(teacher)
    if live is not None:
        stored = list(getattr(live, "fits", ()))
        if max_fits:
            stored = stored[-max_fits:]
        cache = {} if known is None else known
        views = []
        for episode, mixture in stored:
            seen = cache.get(id(mixture))
            if seen is None or seen[0] is not mixture:
                seen = cache[id(mixture)] = (mixture, Fit(int(episode), gaussian_views(mixture)))
            views.append(seen[1])
        if known is not None and len(known) > 2 * max(len(stored), 1):
            keep = {id(m) for _, m in stored}
            for key in [k for k in known if k not in keep]:
                del known[key]
        fits = tuple(views)
    in_list = None
    curriculum = _curriculum(teacher)
    if curriculum is not None and hasattr(curriculum, "niches"):
        niches = curriculum.niches
        in_list = InList(
            tuple(gaussian_views(mixture) for mixture in niches.gmms),
            tuple(float(t) for t in niches.thresholds),
            int(curriculum.index),
            str(curriculum.variant),
        )
    return TeacherDetails(fits, in_list)


def recorded_returns(teacher: Any) -> Any:
    """Every return the teacher's ALP-GMM recorded (normalised to [0, 1] by the reward
    range, so clipped to it), oldest first, or None for teachers that keep none: the
    return curve's past before a page opened."""
    live = _alp_gmm(teacher)
    history = getattr(live, "history", None)
    rewards = getattr(history, "rewards", None)
    return None if rewards is None else rewards.copy()
