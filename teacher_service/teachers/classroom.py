"""The classroom of Meta-ACL's AGAIN: elders, the pre-test set and the choice of an elder.

Meta-ACL (Portelas, Romac, Hofmann, Oudeyer, 2020, arXiv 2011.08463), its method AGAIN:
each student the classroom has trained (an *elder*) leaves three things behind: the
C_raw/R_raw of its ALP-GMM run (our :class:`~teacher_service.teachers.prior.Prior`), its
*knowledge-component profile* at the pre-test (its returns on a fixed set of test tasks
after the pre-training phase) and its final test profile. A new student, after the same
pre-training, takes the pre-test; the k elders nearest to it by pre-test profile are
its candidates, and the one whose final profile scores best gives its curriculum.

The reference code (flowersteam/meta-acl ``teachDRL/teachers/algos/again.py``,
``get_k_experts``, about lines 15-90) does, without ground-truth student parameters:

- k nearest neighbours of the new pre-test vector among the elders' pre-test vectors
  taken at the *same* pre-test epoch, with scikit-learn's ``NearestNeighbors`` (Euclidean
  distance, ``ball_tree``), k reduced to the classroom size when it is smaller;
- each candidate's score is ``round(sum(final test vector), 2)``; the chosen elder is
  the first candidate (in neighbour order, nearest first) with the highest score
  (``np.argmax``).

Ties: scikit-learn leaves the order of equidistant neighbours to its tree; here they
are ordered by their position in the classroom (earlier first), so the choice is a
function of the classroom's order. Score ties go to the nearer candidate, as
``np.argmax`` over the neighbour list does.

The pre-test set (``teacher_controller.py``, ``TeacherController.__init__``, about
lines 80-90): for 2-D task spaces the reference tests on a uniform grid,
``linspace(low, high, n)`` per dimension with both ends included, the first dimension
varying fastest; :func:`pretest_tasks` builds that grid in any dimension. Test returns
are normalised to [0, 1] with the reward range (``np.interp``, which clips) before they
form the profile.

Classroom admission (``toy_env_classroom_maker.ipynb``, "BUILD CLASSROOM"): a finished
run joins the classroom only if its final score is not below its first test's score and
its C_raw keeps at least one Gaussian above the LP threshold (0.2): :func:`admissible`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from teacher_service.teachers.prior import Prior
from teacher_service.teachers.task_space import RewardRange, TaskSpace

__all__ = [
    "ELDER_FORMAT",
    "ELDER_VERSION",
    "POOL_FORMAT",
    "Elder",
    "FrozenPool",
    "Selection",
    "StoredPrior",
    "admissible",
    "classroom_fingerprint",
    "parse_classroom",
    "pretest_tasks",
    "select_elder",
    "stored_prior_from_dict",
]

ELDER_FORMAT = "classroom.elder"
ELDER_VERSION = 1

SCORE_DECIMALS = 2
"""The reference rounds each candidate's score (sum of its final profile) to 2 decimals."""

MAX_PRETEST_TASKS = 10**6


def pretest_tasks(space: TaskSpace, points_per_dim: int) -> np.ndarray:
    """The fixed pre-test set: a uniform grid over the box, corners included.

    ``points_per_dim ** dim`` tasks of shape ``(n, dim)``; the first dimension varies
    fastest, as the reference's ``np.tile``/``np.repeat`` product.
    """
    n = int(points_per_dim)
    if n < 1:
        raise ValueError(f"the pre-test grid needs at least 1 point per dimension, got {n}")
    if n**space.dim > MAX_PRETEST_TASKS:
        raise ValueError(
            f"a pre-test grid of {n} points per dimension in {space.dim} dimensions has "
            f"{n**space.dim} tasks, more than {MAX_PRETEST_TASKS}"
        )
    axes = [
        np.linspace(space.low[d], space.high[d], n) if n > 1 else np.array([space.low[d]])
        for d in range(space.dim)
    ]
    # meshgrid "ij" over reversed axes then reversed columns: dimension 0 varies fastest.
    grid = np.meshgrid(*axes[::-1], indexing="ij")
    return np.column_stack([g.reshape(-1) for g in grid[::-1]])


def check_profile(profile: object, length: int, what: str) -> np.ndarray:
    """``profile`` as a float64 vector of ``length`` finite returns, or a ``ValueError``."""
    try:
        values = np.asarray(profile, dtype=np.float64)
    except (TypeError, ValueError):
        kind = type(profile).__name__
        raise ValueError(f"{what} must be a list of numbers, got {kind}") from None
    if values.ndim != 1:
        raise ValueError(f"{what} must be a flat list of returns, got shape {values.shape}")
    if values.size != length:
        raise ValueError(f"{what} has {values.size} returns, the pre-test set has {length} tasks")
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise ValueError(f"{what} holds a non-finite return (NaN or inf) at task {bad}")
    return values


@dataclass(frozen=True)
class Elder:
    """One student the classroom has trained (Meta-ACL's AGAIN; see the module doc)."""

    name: str
    """How the classroom calls it (a student id)."""
    prior: Prior
    """C_raw/R_raw of its ALP-GMM run."""
    pretest: np.ndarray
    """Raw returns on the pre-test set at the pre-test episode (its KC profile)."""
    pretest_episode: int
    """Episode count of its pre-test (the end of its pre-training phase)."""
    final: np.ndarray
    """Raw returns on the pre-test set at the end of its training."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"an elder needs a non-empty name, got {self.name!r}")
        pretest = check_profile(self.pretest, np.asarray(self.pretest).size, "pretest")
        final = check_profile(self.final, pretest.size, f"elder {self.name!r}: final profile")
        if int(self.pretest_episode) < 0:
            raise ValueError(f"elder {self.name!r}: pretest_episode must be >= 0")
        object.__setattr__(self, "pretest", pretest)
        object.__setattr__(self, "final", final)
        object.__setattr__(self, "pretest_episode", int(self.pretest_episode))

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": ELDER_FORMAT,
            "version": ELDER_VERSION,
            "name": self.name,
            "prior": self.prior.to_dict(),
            "pretest": self.pretest.tolist(),
            "pretest_episode": self.pretest_episode,
            "final": self.final.tolist(),
        }

    @classmethod
    def from_dict(cls, data: object) -> Elder:
        """Parse one elder; every problem is a ``ValueError`` that names it."""
        if isinstance(data, Elder):
            return data
        if not isinstance(data, dict):
            kind = type(data).__name__
            raise ValueError(f"an elder must be a dict (Elder.to_dict()), got {kind}")
        if data.get("format") != ELDER_FORMAT or data.get("version") != ELDER_VERSION:
            raise ValueError(
                f"not an elder of format {ELDER_FORMAT!r} version {ELDER_VERSION}: got "
                f"format={data.get('format')!r} version={data.get('version')!r}"
            )
        try:
            name = data["name"]
            return cls(
                name=name,
                prior=Prior.from_dict(data["prior"]),
                pretest=data["pretest"],
                pretest_episode=int(data["pretest_episode"]),
                final=data["final"],
            )
        except KeyError as missing:
            raise ValueError(f"elder is missing the field {missing}") from None
        except TypeError as error:
            raise ValueError(f"malformed elder: {error}") from None


POOL_FORMAT = "classroom.pool"
"""Format tag of a :class:`FrozenPool`'s JSON form."""


@dataclass(frozen=True)
class FrozenPool:
    """The prior a classroom-again student is stored with: the elders of its classroom's
    pool when it was added (of ``kinds``; all kinds when empty), kept for its life, since
    its teacher's state is tied to that exact classroom (:func:`classroom_fingerprint`)."""

    kinds: tuple[str, ...]
    elders: tuple[Elder, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": POOL_FORMAT,
            "kinds": list(self.kinds),
            "elders": [e.to_dict() for e in self.elders],
        }

    @classmethod
    def from_dict(cls, data: object) -> FrozenPool:
        """Parse the JSON form; every problem is a ``ValueError`` that names it."""
        if not isinstance(data, dict) or data.get("format") != POOL_FORMAT:
            raise ValueError(f"not a classroom pool (format {POOL_FORMAT!r})")
        kinds, elders = data.get("kinds"), data.get("elders")
        if not isinstance(kinds, list) or not all(isinstance(k, str) for k in kinds):
            raise ValueError("a classroom pool's kinds must be a list of strings")
        if not isinstance(elders, list):
            raise ValueError("a classroom pool's elders must be a list")
        return cls(tuple(kinds), tuple(Elder.from_dict(e) for e in elders))


StoredPrior = Prior | FrozenPool
"""What a student is stored with as its prior: an ALP-GMM's C_raw/R_raw (IN, AGAIN) or,
for a classroom-again student, the pool it chooses its elder from."""


def stored_prior_from_dict(data: object) -> StoredPrior:
    """Parse a stored prior's JSON form (:class:`FrozenPool` or :class:`Prior`)."""
    if isinstance(data, dict) and data.get("format") == POOL_FORMAT:
        return FrozenPool.from_dict(data)
    return Prior.from_dict(data)


def parse_classroom(
    classroom: object, space: TaskSpace, reward_range: RewardRange, length: int, episode: int
) -> tuple[Elder, ...]:
    """Validate a classroom (a sequence of elders) for a teacher on ``space``.

    Refuses an empty classroom, duplicate names, priors from another task space or
    reward scale, profiles of the wrong length and pre-tests taken at another episode
    than this teacher's (the reference compares profiles of the same pre-test epoch).
    """
    if classroom is None or isinstance(classroom, str | bytes | dict):
        raise ValueError(
            "the classroom must be a list of elders (Elder or Elder.to_dict()), "
            f"got {type(classroom).__name__}"
        )
    elders = tuple(Elder.from_dict(e) for e in classroom)  # type: ignore[attr-defined]
    if not elders:
        raise ValueError("the classroom is empty: it needs at least one elder to choose from")
    names = [e.name for e in elders]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"the classroom names elders twice: {', '.join(duplicates)}")
    for elder in elders:
        try:
            elder.prior.check_compatible(space, reward_range)
        except ValueError as error:
            raise ValueError(f"elder {elder.name!r}: {error}") from None
        check_profile(elder.pretest, length, f"elder {elder.name!r}: pretest profile")
        if elder.pretest_episode != episode:
            raise ValueError(
                f"elder {elder.name!r} took its pre-test at episode {elder.pretest_episode}, "
                f"this teacher's pre-test is at episode {episode}: their profiles would not "
                "be comparable"
            )
    return elders


def admissible(elder: Elder, delta_lp: float, reward_range: RewardRange) -> str | None:
    """None if ``elder`` may join a classroom, else why not (the reference's notebook rule:
    it progressed between its pre-test and the end, and C_raw has a Gaussian above
    ``delta_lp``)."""
    pretest = sum(reward_range.normalise(float(r)) for r in elder.pretest)
    final = sum(reward_range.normalise(float(r)) for r in elder.final)
    if final < pretest:
        return f"its final profile ({final:.2f}) is below its pre-test profile ({pretest:.2f})"
    if not len(elder.prior.niches(delta_lp)):
        return f"its ALP-GMM run has no Gaussian with LP above {delta_lp}"
    return None


@dataclass(frozen=True)
class Selection:
    """The elder chosen for a new student, and why (for ``GetCurriculumState``)."""

    chosen: int
    """Index in the classroom of the chosen elder."""
    name: str
    neighbours: tuple[int, ...]
    """Classroom indices of the k nearest elders, nearest first."""
    distances: tuple[float, ...]
    """Euclidean distance of each neighbour's pre-test profile to the new student's."""
    scores: tuple[float, ...]
    """Each neighbour's score: the sum of its final profile, rounded to 2 decimals."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "chosen": self.chosen,
            "name": self.name,
            "neighbours": list(self.neighbours),
            "distances": list(self.distances),
            "scores": list(self.scores),
        }


def select_elder(
    pretest: np.ndarray,
    elder_pretests: Sequence[np.ndarray],
    elder_finals: Sequence[np.ndarray],
    names: Sequence[str],
    k: int,
) -> Selection:
    """k nearest elders by pre-test profile, then the best by final profile (module doc).

    All profiles are vectors of the same length (normalised returns in the teacher).
    """
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not len(elder_pretests):
        raise ValueError("the classroom is empty: it needs at least one elder to choose from")
    current = check_profile(pretest, np.asarray(elder_pretests[0]).size, "pre-test profile")
    table = np.array(
        [
            check_profile(p, current.size, f"elder {names[i]!r}: pretest profile")
            for i, p in enumerate(elder_pretests)
        ]
    )
    distances = np.sqrt(np.sum((table - current) ** 2, axis=1))
    order = np.lexsort((np.arange(distances.size), distances))[: min(int(k), distances.size)]
    scores = [round(float(np.sum(elder_finals[i])), SCORE_DECIMALS) for i in order]
    best = int(np.argmax(scores))
    chosen = int(order[best])
    return Selection(
        chosen=chosen,
        name=str(names[chosen]),
        neighbours=tuple(int(i) for i in order),
        distances=tuple(float(distances[i]) for i in order),
        scores=tuple(float(s) for s in scores),
    )


def classroom_fingerprint(elders: Sequence[Elder]) -> str:
    """A short digest of a classroom, stored in teacher states (a restore with another
    classroom is refused)."""
    digest = hashlib.sha256()
    for elder in elders:
        digest.update(elder.name.encode())
        digest.update(np.float64(elder.pretest_episode).tobytes())
        digest.update(elder.pretest.tobytes())
        digest.update(elder.final.tobytes())
        for gmm in elder.prior.gmms:
            digest.update(gmm.mixture.means.tobytes())
            digest.update(gmm.mixture.covariances.tobytes())
            digest.update(np.float64(gmm.reward_mean).tobytes())
    return digest.hexdigest()[:16]
