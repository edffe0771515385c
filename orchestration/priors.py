"""Second runs whose expert curriculum came out empty, and what they ran as instead.

A second run's teacher (IN-*, AGAIN-*) keeps the Gaussians of the first run's GMMs whose
LP is above delta_LP (:meth:`teacher_service.teachers.prior.Prior.niches`). When none
passes, the teacher does not fail: pure IN samples the whole box uniformly (a Random
teacher), AGAIN samples from its live, low-exploration ALP-GMM alone (uniform tasks until
that one's first fit). The condition keeps its label, so a table row called AGAIN-R would
silently hold something else; ``classroom run``, the results table and the report read
:func:`empty_prior` / :func:`empty_priors` to say so.

The delta_LP used here is the one the teacher service got: the experiment's
``[teacher_hyperparameters.<algorithm>]`` value, else the teacher's default.
"""

from __future__ import annotations

from dataclasses import dataclass

from orchestration.graph import Run, RunGraph
from orchestration.layout import ExperimentFolder
from orchestration.spec import ExperimentSpec
from teacher_service.teachers import teacher_hyperparameters
from teacher_service.teachers.prior import Prior

__all__ = ["EmptyPrior", "delta_lp", "empty_prior", "empty_priors", "ran_as"]


@dataclass(frozen=True)
class EmptyPrior:
    """A second run whose teacher kept no Gaussian of its first run's prior."""

    run_id: str
    label: str
    """The condition's label, e.g. ``"again-r"``."""
    seed_id: int
    prior_from: str
    """The first run whose prior it was."""
    delta_lp: float
    gmms: int
    """GMMs in the first run's prior (C_raw), none with a Gaussian above delta_LP."""
    ran_as: str

    def notice(self) -> str:
        """One line for ``classroom run``'s output."""
        return (
            f"WARNING: {self.run_id}'s prior is empty: none of the {self.gmms} GMMs that "
            f"{self.prior_from} fitted by K/2 has a Gaussian with LP > delta_LP = "
            f"{self.delta_lp:g}, so {self.label} runs with an empty expert curriculum, "
            f"as {self.ran_as}"
        )


def _setting(spec: ExperimentSpec, algorithm: str, name: str, fallback: float) -> float:
    default = teacher_hyperparameters(algorithm).get(name, fallback)
    return float(spec.teacher_hyperparameters.get(algorithm, {}).get(name, default))


def delta_lp(spec: ExperimentSpec, algorithm: str) -> float:
    """The delta_LP of ``algorithm``'s teacher in this experiment."""
    return _setting(spec, algorithm, "delta_lp", 0.1)


def ran_as(spec: ExperimentSpec, algorithm: str) -> str:
    """What a second-run teacher with an empty expert curriculum does (see the module
    docstring); the words the notices use."""
    if algorithm.startswith("again-"):
        rho = _setting(spec, algorithm, "rho_low", 0.02)
        return (
            f"a low-exploration ALP-GMM alone (rho = {rho:g}, no random bootstrap: "
            "uniform tasks until its first fit)"
        )
    return "Random (uniform tasks over the whole task space)"


def empty_prior(spec: ExperimentSpec, run: Run, prior: Prior) -> EmptyPrior | None:
    """``run``'s notice if its teacher keeps nothing of ``prior``, else None."""
    if run.prior_from is None:
        return None
    threshold = delta_lp(spec, run.condition.algorithm)
    if len(prior.niches(threshold)):
        return None
    return EmptyPrior(
        run_id=run.run_id,
        label=run.condition.label,
        seed_id=run.seed_id,
        prior_from=run.prior_from,
        delta_lp=threshold,
        gmms=len(prior.gmms),
        ran_as=ran_as(spec, run.condition.algorithm),
    )


def empty_priors(
    spec: ExperimentSpec, graph: RunGraph, folder: ExperimentFolder
) -> list[EmptyPrior]:
    """Every second run of the graph whose first run has exported a prior that leaves
    its teacher nothing, in the graph's order."""
    priors: dict[str, Prior] = {}
    found = []
    for run in graph.runs.values():
        if run.prior_from is None:
            continue
        if run.prior_from not in priors:
            source = folder.run(run.prior_from)
            if not source.has_prior():
                continue
            priors[run.prior_from] = source.read_prior()
        notice = empty_prior(spec, run, priors[run.prior_from])
        if notice is not None:
            found.append(notice)
    return found
