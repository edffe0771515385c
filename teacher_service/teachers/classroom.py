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
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teacher_service.teachers.prior import Prior
from teacher_service.teachers.task_space import RewardRange, TaskSpace

__all__ = [
    "ELDER_FORMAT",
    "ELDER_VERSION",
    "POOL_FORMAT",
    "POOL_VERSION_FORMAT",
    "Elder",
    "FrozenPool",
    "Selection",
    "StoredPrior",
    "admissible",
    "classroom_fingerprint",
    "parse_classroom",
    "pool_reference_from_dict",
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
    _memo: dict[tuple[Any, ...], Any] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    """What is computed once per elder and read by every student that freezes a pool
    with it (issue 26: recomputing it per student made AddStudent take 50 s with 10,000
    elders): its normalised profiles, their sums and its admission, by scale and LP
    threshold. An elder is never changed once built, so these never go stale."""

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

    def normalised(self, reward_range: RewardRange) -> tuple[np.ndarray, np.ndarray]:
        """Its pre-test and final profiles normalised with ``reward_range`` (read-only),
        as a teacher compares them (the reference maps returns to [0, 1] with
        ``np.interp``, which clips: module doc)."""
        key = ("normalised", reward_range.low, reward_range.high)
        cached = self._memo.get(key)
        if cached is None:
            pretest = reward_range.normalise_all(self.pretest)
            final = reward_range.normalise_all(self.final)
            pretest.flags.writeable = final.flags.writeable = False
            cached = self._memo[key] = (pretest, final)
        return cached

    def scores(self, reward_range: RewardRange) -> tuple[float, float]:
        """The sums of its normalised pre-test and final profiles (the pool's scores and
        the admission rule's comparison), summed in order as ``sum()`` always did."""
        key = ("scores", reward_range.low, reward_range.high)
        cached = self._memo.get(key)
        if cached is None:
            pretest, final = self.normalised(reward_range)
            cached = self._memo[key] = (sum(pretest.tolist()), sum(final.tolist()))
        return cached

    def admission(self, delta_lp: float, reward_range: RewardRange) -> str | None:
        """:func:`admissible`, computed once per threshold and scale."""
        key = ("admission", float(delta_lp), reward_range.low, reward_range.high)
        if key not in self._memo:
            pretest, final = self.scores(reward_range)
            reason = None
            if final < pretest:
                reason = (
                    f"its final profile ({final:.2f}) is below its pre-test profile ({pretest:.2f})"
                )
            elif not self.prior.has_niche(delta_lp):
                reason = f"its ALP-GMM run has no Gaussian with LP above {delta_lp}"
            self._memo[key] = reason
        return self._memo[key]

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
"""Format tag of a :class:`FrozenPool`'s JSON form with its elders inline."""
POOL_VERSION_FORMAT = "classroom.pool-version"
"""Format tag of a :class:`FrozenPool` stored by reference: its pool version's number and
its kinds (the elders are the classroom's pool rows that version lists)."""


@dataclass(frozen=True)
class FrozenPool:
    """The prior a classroom-again student is stored with: the elders of its classroom's
    pool when it was added (of ``kinds``; all kinds when empty), kept for its life, since
    its teacher's state is tied to that exact classroom (:func:`classroom_fingerprint`)."""

    kinds: tuple[str, ...]
    elders: tuple[Elder, ...]
    version: int | None = None
    """The classroom's pool version that lists these elders (the store's
    ``pool_versions``, docs/durability.md): the student's row then holds only this
    reference, and students that froze the same elders share them, in the file and in
    memory (issue 26: each stored its own 31.8 MB copy of a 10,000-elder pool). None: the
    elders are stored inline, as before schema 5 (kept by the migration for a copy that
    does not match the pool's rows)."""

    def to_dict(self) -> dict[str, Any]:
        """The stored form: the reference when there is a version, else every elder."""
        if self.version is not None:
            return {
                "format": POOL_VERSION_FORMAT,
                "version": self.version,
                "kinds": list(self.kinds),
            }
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
    """Parse a stored prior's JSON form (:class:`FrozenPool` or :class:`Prior`); a pool
    stored by reference is resolved by the store's reader (:func:`pool_reference_from_dict`)."""
    if isinstance(data, dict) and data.get("format") == POOL_FORMAT:
        return FrozenPool.from_dict(data)
    if isinstance(data, dict) and data.get("format") == POOL_VERSION_FORMAT:
        raise ValueError("a pool version reference needs its classroom's pool to be read")
    return Prior.from_dict(data)


def pool_reference_from_dict(data: object) -> tuple[int, tuple[str, ...]] | None:
    """(version, kinds) of a :class:`FrozenPool` stored by reference; None for another
    stored prior; a ``ValueError`` naming the problem for a malformed reference."""
    if not isinstance(data, dict) or data.get("format") != POOL_VERSION_FORMAT:
        return None
    version, kinds = data.get("version"), data.get("kinds")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"a pool version reference needs a version >= 1, got {version!r}")
    if not isinstance(kinds, list) or not all(isinstance(k, str) for k in kinds):
        raise ValueError("a pool version reference's kinds must be a list of strings")
    return version, tuple(kinds)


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
    counts = Counter(e.name for e in elders)  # linear: a pool may hold 10,000 elders
    duplicates = sorted(name for name, n in counts.items() if n > 1)
    if duplicates:
        raise ValueError(f"the classroom names elders twice: {', '.join(duplicates)}")
    # Whether a prior fits depends only on its box and scale, which a pool's elders
    # share: each distinct one is checked once (issue 26: 0.65 ms per elder otherwise).
    fits: dict[tuple[bytes, bytes, float, float], str] = {}
    for elder in elders:
        prior = elder.prior
        key = (
            prior.space.low.tobytes(),
            prior.space.high.tobytes(),
            prior.reward_range.low,
            prior.reward_range.high,
        )
        if key not in fits:
            try:
                prior.check_compatible(space, reward_range)
                fits[key] = ""
            except ValueError as error:
                fits[key] = str(error)
        if fits[key]:
            raise ValueError(f"elder {elder.name!r}: {fits[key]}")
        if elder.pretest.size != length:  # an Elder's profiles are finite vectors already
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
    ``delta_lp``). Computed once per elder, threshold and scale (:meth:`Elder.admission`),
    not once per student that freezes the pool."""
    return elder.admission(delta_lp, reward_range)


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
    elder_pretests: Sequence[np.ndarray] | np.ndarray,
    elder_finals: Sequence[np.ndarray],
    names: Sequence[str],
    k: int,
) -> Selection:
    """k nearest elders by pre-test profile, then the best by final profile (module doc).

    All profiles are vectors of the same length (normalised returns in the teacher).
    ``elder_pretests`` may be one 2-D array, a row per elder (what a teacher keeps for a
    large classroom: checked as a whole, not row by row).
    """
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not len(elder_pretests):
        raise ValueError("the classroom is empty: it needs at least one elder to choose from")
    current = check_profile(pretest, np.asarray(elder_pretests[0]).size, "pre-test profile")
    if isinstance(elder_pretests, np.ndarray) and elder_pretests.ndim == 2:
        table = elder_pretests.astype(np.float64, copy=False)
        finite = np.isfinite(table).all(axis=1)
        if not finite.all():
            bad = int(np.flatnonzero(~finite)[0])
            check_profile(table[bad], current.size, f"elder {names[bad]!r}: pretest profile")
    else:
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
