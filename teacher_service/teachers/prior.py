"""The prior a first run hands to the second: C_raw and R_raw (AGAIN Sec. 3, appendix B).

C_raw is the sequence of GMMs an ALP-GMM teacher fitted during the first run; R_raw[t]
is the mean normalised return of the last 50 episodes run under GMM t. The prior keeps
both raw lists: the delta_LP filter that turns them into C and R belongs to the IN
teacher reading the prior (:meth:`Prior.niches`), so one exported prior can be re-used
with another threshold.

A :class:`Prior` is what ``export_prior`` returns and what IN/AGAIN teachers, the
registry and the clients take; a built one is always valid (checked on construction).
``Prior.to_dict`` / ``Prior.from_dict`` are its versioned, JSON-able form (lists of
floats), used only where a prior is written as JSON: a run folder's ``prior.json``, the
service's database, a teacher state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.task_space import RewardRange, TaskSpace

__all__ = ["PRIOR_FORMAT", "PRIOR_VERSION", "Niches", "Prior", "PriorGMM"]

PRIOR_FORMAT = "classroom.prior"
PRIOR_VERSION = 1


_SPACES: dict[str, TaskSpace] = {}
"""Task spaces read from priors, by their JSON values: a classroom's pool of thousands of
elders has one box, so it is parsed and checked once, not once per elder (issue 26)."""


def _shared_space(low: object, high: object) -> TaskSpace:
    """``TaskSpace.from_bounds(low, high)``, one object per distinct pair (they are never
    changed); an invalid pair raises as ``from_bounds`` does."""
    key = repr((low, high))
    space = _SPACES.get(key)
    if space is None:
        space = TaskSpace.from_bounds(low, high)  # type: ignore[arg-type]
        if len(_SPACES) < 256:
            _SPACES[key] = space
    return space


@dataclass(frozen=True)
class PriorGMM:
    """One GMM of C_raw with its R_raw entry."""

    episode: int
    """Episode count of the first run when this GMM was fitted."""
    mixture: ALPMixture
    reward_mean: float
    """R_raw entry: mean normalised return of the last 50 episodes under this GMM."""


@dataclass(frozen=True)
class Niches:
    """C and R after the delta_LP filter: the expert curriculum of IN."""

    gmms: tuple[ALPMixture, ...]
    thresholds: tuple[float, ...]

    def __len__(self) -> int:
        return len(self.gmms)

    def pool(self) -> ALPMixture | None:
        """IN-P's single mixture: every Gaussian of C."""
        return ALPMixture.union(self.gmms) if self.gmms else None


@dataclass(frozen=True)
class Prior:
    """C_raw and R_raw of a first run, with the task space and reward range it used."""

    space: TaskSpace
    reward_range: RewardRange
    gmms: tuple[PriorGMM, ...]
    episodes: int

    def __post_init__(self) -> None:
        for t, gmm in enumerate(self.gmms):
            if gmm.mixture.task_dim != self.space.dim:
                raise ValueError(
                    f"GMM {t} has {gmm.mixture.task_dim} task dimensions, "
                    f"the prior's task space has {self.space.dim}"
                )
            if not math.isfinite(gmm.reward_mean):
                raise ValueError(f"GMM {t} has a non-finite reward_mean")

    def niches(self, delta_lp: float) -> Niches:
        """Keep Gaussians with LP_kt above ``delta_lp``; drop GMMs left empty."""
        kept, thresholds = [], []
        for gmm in self.gmms:
            keep = np.flatnonzero(gmm.mixture.alp > delta_lp)
            if keep.size:
                subset = gmm.mixture.subset(keep)
                kept.append(
                    ALPMixture(
                        subset.weights, subset.means, subset.covariances, ("in",) * keep.size
                    )
                )
                thresholds.append(gmm.reward_mean)
        return Niches(tuple(kept), tuple(thresholds))

    def has_niche(self, delta_lp: float) -> bool:
        """Whether :meth:`niches` keeps anything (a Gaussian with LP_kt above ``delta_lp``),
        without building the kept mixtures: the classroom's admission rule asks only this,
        for every elder of a pool (issue 26: building them cost 3.6 ms per elder)."""
        return any(bool(np.any(gmm.mixture.alp > delta_lp)) for gmm in self.gmms)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": PRIOR_FORMAT,
            "version": PRIOR_VERSION,
            "task_space": self.space.to_dict(),
            "reward_range": self.reward_range.to_list(),
            "episodes": self.episodes,
            "gmms": [
                {
                    "episode": g.episode,
                    "reward_mean": g.reward_mean,
                    "weights": g.mixture.weights.tolist(),
                    "means": g.mixture.means.tolist(),
                    "covariances": g.mixture.covariances.tolist(),
                }
                for g in self.gmms
            ],
        }

    @classmethod
    def from_dict(cls, data: object) -> Prior:
        """Parse and validate an exported prior; every problem is a named ``ValueError``."""
        if not isinstance(data, dict):
            raise ValueError(
                f"a prior's JSON form must be a dict (Prior.to_dict()), got {type(data).__name__}"
            )
        if data.get("format") != PRIOR_FORMAT or data.get("version") != PRIOR_VERSION:
            raise ValueError(
                f"not a prior of format {PRIOR_FORMAT!r} version {PRIOR_VERSION}: got "
                f"format={data.get('format')!r} version={data.get('version')!r}"
            )
        try:
            space = _shared_space(data["task_space"]["low"], data["task_space"]["high"])
            reward_range = RewardRange.from_pair(data["reward_range"])
            gmms = []
            for entry in data["gmms"]:
                mixture = ALPMixture(entry["weights"], entry["means"], entry["covariances"])
                reward_mean = float(entry["reward_mean"])
                gmms.append(PriorGMM(int(entry["episode"]), mixture, reward_mean))
            episodes = int(data["episodes"])
        except KeyError as missing:
            raise ValueError(f"prior is missing the field {missing}") from None
        except TypeError as error:
            raise ValueError(f"malformed prior: {error}") from None
        return cls(space, reward_range, tuple(gmms), episodes)

    def check_compatible(self, space: TaskSpace, reward_range: RewardRange) -> None:
        """Raise ``ValueError`` unless the prior was recorded on this task space and scale."""
        if not space.same_as(self.space.low, self.space.high):
            raise ValueError(
                f"prior comes from another task space: it was recorded on "
                f"{self.space.to_dict()}, this teacher's is {space.to_dict()}"
            )
        if not np.allclose(reward_range.to_list(), self.reward_range.to_list()):
            raise ValueError(
                f"prior was recorded with reward_range {self.reward_range.to_list()}, this "
                f"teacher uses {reward_range.to_list()}: its LP values and reward thresholds "
                "would be on another scale"
            )
