"""Classroom AGAIN: a new student's curriculum chosen among the classroom's elders.

Meta-ACL (Portelas, Romac, Hofmann, Oudeyer, 2020, arXiv 2011.08463), its method
AGAIN, as the reference code runs it (flowersteam/meta-acl commit 7d2d5b9,
``teachDRL/teachers/algos/again.py``, class ``AGAIN`` with ``use_alpgmm`` and
``stop_R``, expert type R, as the readme's toy workflow launches it); where the paper
and the code differ this follows the code (docs/classroom-teaching.md lists both):

1. **Pre-training.** For ``pretrain_episodes`` episodes the teacher is an ALP-GMM
   (``rho`` = 10% random tasks, uniform until its first fit). It is bit for bit the
   ALP-GMM teacher with the same seed.
2. **Pre-test.** The student's returns on the fixed pre-test set (:func:`pretest_tasks`,
   a grid of ``pretest_grid`` points per dimension) arrive through
   :meth:`ClassroomAGAINTeacher.receive_pretest`. Until they do, the teacher stays an
   ALP-GMM, also past ``pretrain_episodes`` (a late pre-test is taken as it comes, and
   recorded; ``curriculum_state().extra["pretest_due"]`` says it is awaited); a pre-test
   before ``pretrain_episodes`` or a second one is refused.
3. **Selection** (:func:`~teacher_service.teachers.classroom.select_elder`): the ``k``
   elders nearest by pre-test profile, then the one whose final profile sums highest.
4. **AGAIN-R** with the chosen elder's C_raw/R_raw: IN-R over its Gaussians with LP above
   ``delta_lp`` (0.2 in this variant), advancing when the mean of the last
   ``reward_window`` (10) IN returns is ``>=`` R[i] (``again.py`` compares with ``>=``),
   mixed with the live ALP-GMM, which is the pre-training ALP-GMM carried on (history and
   fits kept), with ``rho_low`` = 2% random tasks.
5. **End of the expert curriculum** (``stop_at_end``, the reference's ``stop_R``): at
   the first episode on C's last GMM once the live ALP-GMM has fitted (the condition is
   read before the episode is applied) the R window stops, the random ratio becomes
   ``rho_after_stop`` (the reference's ``in_end_rnd``, which defaults to the 2% of step 4),
   and the last IN GMM *stays*, with its LP values re-estimated: each IN Gaussian keeps
   the live ALP of the last 100 episodes drawn from it, and every 100 such episodes its
   LP becomes their mean (0 if it has none). This is not AGAIN-R's end rule of the
   2020 paper's code (``egt.py``: 250 episodes, then drop IN), which
   :class:`~teacher_service.teachers.again.AGAINRewardTeacher` follows.

``restart_after_pretest``: the reference's ``send_test_info`` returns this flag to the
trainer, which then re-initialises the learner (``run.py``); the teacher itself changes
nothing. :meth:`~ClassroomAGAINTeacher.receive_pretest` returns it the same way.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from teacher_service.teachers.again import _MAX_PENDING, AGAINRewardTeacher
from teacher_service.teachers.alp_gmm import ALPGMMTeacher
from teacher_service.teachers.base import CurriculumState, PretestAnswer, Teacher, gaussian_views
from teacher_service.teachers.classroom import (
    Elder,
    Selection,
    admissible,
    check_profile,
    classroom_fingerprint,
    parse_classroom,
    pretest_tasks,
    select_elder,
)
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.prior import Prior

__all__ = ["REFRESH_EVERY", "REFRESH_WINDOW", "ClassroomAGAINTeacher", "PretestOutcome"]

REFRESH_EVERY = 100
"""After the end of C: IN episodes between two LP re-estimates (hard-coded in again.py)."""
REFRESH_WINDOW = 100
"""After the end of C: live ALP values kept per IN Gaussian (``deque(maxlen=100)``)."""


@dataclass(frozen=True)
class PretestOutcome(PretestAnswer):
    """What :meth:`ClassroomAGAINTeacher.receive_pretest` decided; ``restart_student`` is
    its ``restart_after_pretest`` flag."""

    selection: Selection


class _ElderCurriculum(AGAINRewardTeacher):
    """AGAIN-R on an elder's prior with ``again.py``'s end rule (module docstring, 5)."""

    def __init__(self, refresh_at_end: bool, rho_after_stop: float, **arguments: Any) -> None:
        super().__init__(**arguments, stop_at_end=False)
        self.refresh_at_end = bool(refresh_at_end)
        self.rho_after_stop = float(rho_after_stop)
        self.refreshing = False
        """True once C's end is reached (the R window is frozen)."""
        self.alp_windows: list[deque[float]] = []
        self.added_since_refresh = 0
        self.refreshes = 0
        self.refreshed_alp: np.ndarray | None = None
        self._in_origin: OrderedDict[bytes, int] = OrderedDict()
        self._last_index: int | None = None
        self._refresh_key: tuple[int, int] | None = None
        self._refresh_mixture: ALPMixture | None = None

    def curriculum_version(self) -> int:
        # Also moves on every LP re-estimate after C's end (it changes the mixture).
        return super().curriculum_version() + self.refreshes

    @property
    def random_ratio(self) -> float:
        return self.rho_after_stop if self.refreshing else self.rho_low

    def composite(self) -> ALPMixture | None:
        if not self.refreshing or self.refreshed_alp is None:
            return super().composite()
        key = (self.refreshes, self.alp_gmm.fit_count)
        if key != self._refresh_key:
            last = self.curriculum.current()
            assert last is not None  # refreshing starts on C's last GMM only
            means = last.means.copy()
            means[:, -1] = self.refreshed_alp
            parts = [ALPMixture(last.weights, means, last.covariances, last.sources)]
            if self.alp_gmm.mixture is not None:
                parts.append(self.alp_gmm.mixture)
            self._refresh_mixture = ALPMixture.union(parts)
            self._refresh_key = key
        return self._refresh_mixture

    def _draw(self) -> tuple[np.ndarray, int | None]:
        task, index = super()._draw()
        self._last_index = index
        return task, index

    def _sample(self) -> np.ndarray:
        task = super()._sample()
        key = task.tobytes()
        if self._pending.get(key) and self._last_index is not None:
            self._in_origin[key] = self._last_index  # IN Gaussians come first
            if len(self._in_origin) > _MAX_PENDING:
                self._in_origin.popitem(last=False)
        return task

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        key = task.tobytes()
        from_in = self._pending.pop(key, False)
        in_index = self._in_origin.pop(key, None)
        # As in the reference, the end condition is read before this episode is applied.
        if self.refreshing and self.added_since_refresh == REFRESH_EVERY:
            self.refreshed_alp = np.array(
                [float(np.mean(w)) if w else 0.0 for w in self.alp_windows], dtype=np.float64
            )
            self.added_since_refresh = 0
            self.refreshes += 1
        elif (
            self.refresh_at_end
            and not self.refreshing
            and self.curriculum.at_last
            and self.alp_gmm.fit_count > 0
        ):
            last = self.curriculum.current()
            assert last is not None
            self.refreshing = True
            self.alp_windows = [deque(maxlen=REFRESH_WINDOW) for _ in range(last.size)]
            self.added_since_refresh = 0
            self.refreshed_alp = last.alp.copy()
        self.alp_gmm._record(task, raw_reward)
        if not self.refreshing:
            self.curriculum.observe(reward, from_in)
        elif from_in and in_index is not None and in_index < len(self.alp_windows):
            self.alp_windows[in_index].append(float(self.alp_gmm.history.alps[-1]))
            self.added_since_refresh += 1

    def _extra(self) -> dict[str, float]:
        extra = super()._extra()
        if self.refresh_at_end:
            extra["in_refreshing"] = 1.0 if self.refreshing else 0.0
            extra["in_refreshes"] = float(self.refreshes)
        return extra

    def hyperparameters(self) -> dict[str, Any]:
        return {
            **super().hyperparameters(),
            "refresh_at_end": self.refresh_at_end,
            "rho_after_stop": self.rho_after_stop,
        }

    def _state(self) -> dict[str, Any]:
        return {
            **super()._state(),
            "refreshing": self.refreshing,
            "alp_windows": [np.array(w, dtype=np.float64) for w in self.alp_windows],
            "added_since_refresh": self.added_since_refresh,
            "refreshes": self.refreshes,
            "refreshed_alp": np.array(
                [] if self.refreshed_alp is None else self.refreshed_alp, dtype=np.float64
            ),
            "in_origin_tasks": np.array(
                [np.frombuffer(k, dtype=np.float64) for k in self._in_origin], dtype=np.float64
            ).reshape(-1, self.space.dim),
            "in_origin_index": np.array(list(self._in_origin.values()), dtype=np.int64),
        }

    def _restore(self, state: dict[str, Any]) -> None:
        refreshing = bool(state["refreshing"])
        windows = [
            deque(np.asarray(w, dtype=np.float64).reshape(-1).tolist(), maxlen=REFRESH_WINDOW)
            for w in state["alp_windows"]
        ]
        refreshed = np.asarray(state["refreshed_alp"], dtype=np.float64).reshape(-1)
        tasks = np.asarray(state["in_origin_tasks"], dtype=np.float64).reshape(-1, self.space.dim)
        indices = np.asarray(state["in_origin_index"], dtype=np.int64).reshape(-1)
        if tasks.shape[0] != indices.size:
            raise ValueError("in_origin_tasks and in_origin_index differ in length")
        added, refreshes = int(state["added_since_refresh"]), int(state["refreshes"])
        if refreshing and (refreshed.size != len(windows) or not len(windows)):
            raise ValueError("inconsistent end-of-curriculum LP state")
        if not 0 <= added <= REFRESH_EVERY or refreshes < 0:
            raise ValueError("inconsistent end-of-curriculum counters")
        super()._restore(state)
        self.refreshing = refreshing
        self.alp_windows = windows
        self.added_since_refresh = added
        self.refreshes = refreshes
        self.refreshed_alp = refreshed if refreshing else None
        self._in_origin = OrderedDict(
            (np.ascontiguousarray(t).tobytes(), int(i)) for t, i in zip(tasks, indices, strict=True)
        )
        self._refresh_key = None


class ClassroomAGAINTeacher(Teacher):
    """Pre-training under ALP-GMM, a pre-test, then AGAIN-R on the best-suited elder's
    curriculum (module docstring)."""

    name = "classroom-again"
    takes_pretest = True

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = (-150.0, 350.0),
        classroom: Sequence[Elder | dict[str, Any]] | None = None,
        k: int = 5,
        pretest_grid: int = 15,
        pretrain_episodes: int = 20_000,
        restart_after_pretest: bool = False,
        rho: float = 0.1,
        rho_low: float = 0.02,
        delta_lp: float = 0.2,
        reward_window: int = 10,
        advance_on_tie: bool = True,
        stop_at_end: bool = True,
        rho_after_stop: float = 0.02,
        fit_rate: int = 250,
        min_components: int = 2,
        max_components: int = 10,
        em_max_iter: int = 100,
        gmm_backend: str = "numpy",
    ) -> None:
        """
        Args:
            low, high, seed, reward_range: as for every teacher; must match the elders'.
            classroom: the elders (:class:`Elder` or ``Elder.to_dict()``), required; those
                the reference's classroom builder would leave out (no progress, no
                Gaussian above ``delta_lp``) are set aside and listed in
                :meth:`classroom_report`.
            k: elders compared by final profile (5 in ``toy_run.py``; 3 in ``run.py``).
            pretest_grid: points per dimension of the pre-test grid (15: the 225 test
                tasks of ``run.py``; the toy's classroom profile is its 20 x 20 cells).
            pretrain_episodes: length of the ALP-GMM pre-training (20,000: the readme's
                ``-pt 2`` test epochs of ``toy_run.py``'s 10,000 episodes).
            restart_after_pretest: returned by :meth:`receive_pretest` (off by default).
            rho: random ratio of the pre-training ALP-GMM (10%, hard-coded in again.py).
            rho_low: random ratio after the pre-test (2%, the readme's ``-rnd 2``).
            delta_lp: LP threshold of the elder's C (0.2, ``load_expert_trajectory``).
            reward_window: IN-R's window (10, ``toy_run.py``'s ``--r_list_len``).
            advance_on_tie: IN-R advances on ``>=`` (True, as again.py compares).
            stop_at_end: the end rule of C (module docstring, 5; the readme's ``-sR``).
            rho_after_stop: random ratio after C's end (``in_end_rnd``: 2%).
            fit_rate, min_components, max_components, em_max_iter, gmm_backend: the
                ALP-GMM of both phases (see :class:`ALPGMMTeacher`).
        """
        super().__init__(low, high, seed, reward_range)
        if int(k) < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if int(pretrain_episodes) < 0:
            raise ValueError(f"pretrain_episodes must be >= 0, got {pretrain_episodes}")
        for label, value in (("rho_low", rho_low), ("rho_after_stop", rho_after_stop)):
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"{label} must be a probability in [0, 1], got {value}")
        if not 0.0 <= float(delta_lp) <= 1.0:
            raise ValueError(f"delta_lp must be in [0, 1] (normalised LP), got {delta_lp}")
        if int(reward_window) < 1:
            raise ValueError(f"reward_window must be >= 1, got {reward_window}")
        self.k = int(k)
        self.pretest_grid = int(pretest_grid)
        self.pretest_set = pretest_tasks(self.space, self.pretest_grid)
        self.pretrain_episodes = int(pretrain_episodes)
        self.restart_after_pretest = bool(restart_after_pretest)
        self.rho_low = float(rho_low)
        self.delta_lp = float(delta_lp)
        self.reward_window = int(reward_window)
        self.advance_on_tie = bool(advance_on_tie)
        self.stop_at_end = bool(stop_at_end)
        self.rho_after_stop = float(rho_after_stop)
        self._alp_gmm_arguments: dict[str, Any] = {
            "rho": float(rho),
            "fit_rate": int(fit_rate),
            "min_components": int(min_components),
            "max_components": int(max_components),
            "em_max_iter": int(em_max_iter),
            "gmm_backend": gmm_backend,
        }
        if classroom is None:
            raise ValueError(
                f"teacher {self.name!r} needs a classroom: pass classroom=<a list of elders>"
            )
        self.classroom = parse_classroom(
            classroom,
            self.space,
            self.reward_range,
            len(self.pretest_set),
            self.pretrain_episodes,
        )
        self.excluded: dict[str, str] = {}
        """Elders set aside by the admission rule, with the reason."""
        for elder in self.classroom:
            reason = admissible(elder, self.delta_lp, self.reward_range)
            if reason is not None:
                self.excluded[elder.name] = reason
        self._admitted = [i for i, e in enumerate(self.classroom) if e.name not in self.excluded]
        if not self._admitted:
            reasons = "; ".join(f"{n}: {r}" for n, r in self.excluded.items())
            raise ValueError(f"no elder of the classroom can teach: {reasons}")
        self._fingerprint = classroom_fingerprint(self.classroom)
        self._table: tuple[np.ndarray, list[np.ndarray], list[str]] | None = None
        """The admitted elders' normalised pre-tests (one row each), finals and names,
        built at the first selection (a pool may hold 10,000 elders)."""
        self.alp_gmm = self._new_alp_gmm()
        self._fitter: Any = None
        self.pretest: np.ndarray | None = None
        """The new student's normalised pre-test profile, once received."""
        self.pretest_episode: int | None = None
        self.selection: Selection | None = None
        self.expert: _ElderCurriculum | None = None
        """AGAIN-R on the chosen elder's prior, after the pre-test."""

    # -- the pre-test ----------------------------------------------------------------

    def pretest_tasks(self) -> np.ndarray:
        """The fixed pre-test set: the tasks whose returns :meth:`receive_pretest` takes."""
        return self.pretest_set.copy()

    @property
    def pretest_due(self) -> bool:
        """True once pre-training is over and the pre-test has not arrived."""
        return self.pretest is None and self.episodes >= self.pretrain_episodes

    def receive_pretest(self, profile: object) -> PretestOutcome:
        """Take the pre-test: raw returns on :meth:`pretest_tasks`, in that order.

        Chooses the elder and switches to AGAIN-R. Raises ``ValueError`` (changing
        nothing) for a profile of the wrong length or with a non-finite return, a
        pre-test before ``pretrain_episodes`` episodes, or a second pre-test.
        """
        if self.pretest is not None:
            raise ValueError(
                f"the pre-test was already taken (at episode {self.pretest_episode}); "
                "a student takes it once"
            )
        if self.episodes < self.pretrain_episodes:
            raise ValueError(
                f"the pre-test comes after {self.pretrain_episodes} pre-training episodes; "
                f"this student has run {self.episodes}"
            )
        raw = check_profile(profile, len(self.pretest_set), "pre-test profile")
        normalised = self._normalise(raw)
        selection, expert = self._choose(normalised)
        self.pretest, self.pretest_episode = normalised, self.episodes
        self.selection, self.expert = selection, expert
        return PretestOutcome(restart_student=self.restart_after_pretest, selection=selection)

    def classroom_report(self) -> dict[str, Any]:
        """The classroom and the choice, for display: elders, set-aside elders with the
        reason, and (after the pre-test) the neighbours' distances and scores."""
        return {
            "elders": [e.name for e in self.classroom],
            "excluded": dict(self.excluded),
            "pretest_episode": self.pretest_episode,
            "selection": None if self.selection is None else self.selection.to_dict(),
        }

    def _normalise(self, raw: np.ndarray) -> np.ndarray:
        return self.reward_range.normalise_all(raw)

    def _choose(self, normalised: np.ndarray) -> tuple[Selection, _ElderCurriculum]:
        selection = self._select(normalised)
        return selection, self._new_expert(self.classroom[selection.chosen], self.alp_gmm)

    def _select(self, normalised: np.ndarray) -> Selection:
        if self._table is None:
            profiles = [self.classroom[i].normalised(self.reward_range) for i in self._admitted]
            self._table = (
                np.array([pretest for pretest, _ in profiles], dtype=np.float64),
                [final for _, final in profiles],
                [self.classroom[i].name for i in self._admitted],
            )
        pretests, finals, names = self._table
        local = select_elder(normalised, pretests, finals, names, self.k)
        return Selection(
            chosen=self._admitted[local.chosen],
            name=local.name,
            neighbours=tuple(self._admitted[i] for i in local.neighbours),
            distances=local.distances,
            scores=local.scores,
        )

    def _new_alp_gmm(self) -> ALPGMMTeacher:
        teacher = ALPGMMTeacher(
            self.space.low,
            self.space.high,
            self.seed,
            self.reward_range.to_list(),
            random_bootstrap=True,
            **self._alp_gmm_arguments,
        )
        if getattr(self, "_fitter", None) is not None:
            teacher.use_fitter(self._fitter)
        return teacher

    def _new_expert(self, elder: Elder, live: ALPGMMTeacher) -> _ElderCurriculum:
        # The expert phase draws from a stream of its own, spawned from the seed.
        seed = int(np.random.SeedSequence(self.seed).spawn(2)[1].generate_state(1)[0])
        arguments = {k: v for k, v in self._alp_gmm_arguments.items() if k != "rho"}
        expert = _ElderCurriculum(
            refresh_at_end=self.stop_at_end,
            rho_after_stop=self.rho_after_stop,
            low=self.space.low,
            high=self.space.high,
            seed=seed,
            reward_range=self.reward_range.to_list(),
            prior=elder.prior,
            rho_low=self.rho_low,
            delta_lp=self.delta_lp,
            reward_window=self.reward_window,
            advance_on_tie=self.advance_on_tie,
            **arguments,
        )
        expert.alp_gmm = live  # the pre-training ALP-GMM goes on as the live one
        expert._composite_key = None
        return expert

    # -- the teacher protocol ----------------------------------------------------------

    def use_fitter(self, fitter: Any) -> None:
        self._fitter = fitter
        self.alp_gmm.use_fitter(fitter)

    def curriculum_version(self) -> int:
        if self.expert is None:
            return self.alp_gmm.curriculum_version()
        # The switch to the elder's curriculum (at the pre-test) is a change too.
        return 1 + self.expert.curriculum_version()  # its live ALP-GMM is self.alp_gmm

    def next_update_refits(self) -> bool:
        return self.alp_gmm.next_update_refits()  # every episode reaches the live ALP-GMM

    def _sample(self) -> np.ndarray:
        if self.expert is None:
            return self.alp_gmm._sample()
        return self.expert._sample()

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        if self.expert is None:
            self.alp_gmm._record(task, raw_reward)
        else:
            self.expert._record(task, raw_reward)

    def curriculum_state(self) -> CurriculumState:
        extra: dict[str, float] = {
            "phase": 0.0 if self.expert is None else 1.0,
            "pretest_due": 1.0 if self.pretest_due else 0.0,
            "pretrain_episodes": float(self.pretrain_episodes),
        }
        if self.expert is None:
            mixture = self.alp_gmm.mixture
            return CurriculumState(
                algorithm=self.name,
                episodes=self.episodes,
                fit_count=self.alp_gmm.fit_count,
                random_ratio=1.0 if mixture is None else self.alp_gmm.rho,
                gaussians=() if mixture is None else gaussian_views(mixture),
                extra=extra,
            )
        assert self.selection is not None and self.pretest_episode is not None
        inner = self.expert.curriculum_state()
        best = self.selection.neighbours.index(self.selection.chosen)
        extra.update(
            {
                "pretest_episode": float(self.pretest_episode),
                "elder": float(self.selection.chosen),
                "elder_distance": self.selection.distances[best],
                "elder_score": self.selection.scores[best],
                **inner.extra,
            }
        )
        return CurriculumState(
            algorithm=self.name,
            episodes=self.episodes,
            fit_count=inner.fit_count,
            random_ratio=inner.random_ratio,
            gaussians=inner.gaussians,
            in_index=inner.in_index,
            in_length=inner.in_length,
            extra=extra,
        )

    def export_prior(self) -> Prior:
        """The ALP-GMM's C_raw/R_raw over both phases: this student can become an elder."""
        return self.alp_gmm.export_prior()

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "k": self.k,
            "pretest_grid": self.pretest_grid,
            "pretrain_episodes": self.pretrain_episodes,
            "restart_after_pretest": self.restart_after_pretest,
            "rho_low": self.rho_low,
            "delta_lp": self.delta_lp,
            "reward_window": self.reward_window,
            "advance_on_tie": self.advance_on_tie,
            "stop_at_end": self.stop_at_end,
            "rho_after_stop": self.rho_after_stop,
            "alp_gmm": self.alp_gmm.hyperparameters(),
        }

    def _state(self) -> dict[str, Any]:
        state: dict[str, Any] = {
            "classroom": self._fingerprint,
            "pretest": np.array([] if self.pretest is None else self.pretest, dtype=np.float64),
            "pretest_episode": -1 if self.pretest_episode is None else self.pretest_episode,
            "elder": "" if self.selection is None else self.selection.name,
        }
        if self.expert is None:
            state["alp_gmm"] = self.alp_gmm.state_dict()
        else:
            state["expert"] = self.expert.state_dict()
        return state

    def _restore(self, state: dict[str, Any]) -> None:
        if state["classroom"] != self._fingerprint:
            raise ValueError("state was saved with another classroom (different elders)")
        episode = int(state["pretest_episode"])
        live = self._new_alp_gmm()
        if episode < 0:
            live.load_state_dict(state["alp_gmm"])
            self.alp_gmm, self.expert = live, None
            self.pretest = self.pretest_episode = self.selection = None
            return
        profile = check_profile(state["pretest"], len(self.pretest_set), "stored pre-test")
        if episode < self.pretrain_episodes:
            raise ValueError(f"stored pre-test at episode {episode} precedes pre-training's end")
        selection = self._select(profile)
        if selection.name != state["elder"]:
            raise ValueError(
                f"stored choice {state['elder']!r} differs from this classroom's "
                f"choice {selection.name!r}"
            )
        expert = self._new_expert(self.classroom[selection.chosen], live)
        expert.load_state_dict(state["expert"])
        self.alp_gmm, self.expert = live, expert
        self.pretest, self.pretest_episode, self.selection = profile, episode, selection
