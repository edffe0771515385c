"""The student worker: one Ray actor per student run (the only module here with side effects).

It connects to the teacher service (:class:`teacher_service.client.sync.TeacherClient`), runs
the ``RunEpisodes`` stream (next task in, episode result out), trains its
:class:`~student_worker.learners.Learner`, evaluates every ``eval_every`` budget units,
appends metrics to ``metrics.jsonl`` (and TensorBoard scalars under ``tb/``, written with
tensorboardX, see :func:`_open_scalars`) and checkpoints every ``checkpoint_every`` units.
After a resume, TensorBoard shows what ``metrics.jsonl`` holds: the evaluations after the
checkpoint, which the replay redoes, are purged from its view (not repeated).

Exactly-once episodes across crashes (the reconciliation of learner and teacher)
-------------------------------------------------------------------------------
The teacher acknowledges every episode at once; the learner is checkpointed only now and
then. So that a restarted worker neither loses an acknowledged episode nor makes the
teacher count one twice, the worker keeps a write-ahead journal, ``episodes.jsonl``:

1. run the episode of task ``n`` (the learner trains on it);
2. append ``{n, task_id, task, reward, steps}`` to the journal (flushed to the OS);
3. report it on the stream; the acknowledgement carries task ``n + 1``.

A checkpoint (``checkpoint/``: the learner plus ``state.json`` with the episode count,
the budget used and the pending task) is one directory, replaced as a whole. On resume
the worker loads it, then *replays* every journal row after it: the learner trains
again on the same task (the toy student is deterministic, so it reaches exactly the
state it had; SAC re-collects the episode), and the report is not sent again, because
row ``n + 1`` exists only if report ``n`` was acknowledged. The last row is re-sent: the
server applies a task id once and answers a repeat with the task it issued the first
time, so whether or not the crash beat the acknowledgement, the teacher counts it once
and the worker continues with the same next task. When the teacher service itself goes
away, the client re-opens the stream and re-sends the same report until it is back
(up to ``reconnect_timeout_s``). The teacher's count and the learner's count are then
equal, and the toy study gives the same final numbers as an uninterrupted one.

The one gap: a crash between the very first task's issue and the first checkpoint leaves
that task outstanding in the teacher (the restarted worker asks for a new first task).
The worker checkpoints right after receiving the first task to keep the window small.

With object storage (``WorkerConfig.storage``) the run folder is a local copy in this
node's scratch folder: before it resumes the worker makes it what storage holds, each
journal row reaches storage before its report, and each checkpoint is uploaded after it
is written (:mod:`student_worker.storage`), so the run resumes on any node. A stage that
ends deletes its local copy (storage holds it all; a walker's is about 0.5 GB), so a
node's disk holds only the runs it is training.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass, field
from json.encoder import encode_basestring_ascii as _json_string
from pathlib import Path
from typing import Any

import numpy as np

from student_worker.hardware import describe, other_cpu_notice
from student_worker.kinds import make_learner
from student_worker.learners import Learner, LearnerSpec, commit_dir, fresh_dir, readable_dir
from student_worker.run_folder import RunFolder, write_json
from student_worker.run_state import PendingTask, RunState
from student_worker.storage import RunStore, Storage
from teacher_service.threads import limit_threads

__all__ = ["StageResult", "StudentWorker", "WorkerConfig"]

PROGRESS_EVERY_S = 2.0
"""How often a worker refreshes ``progress.json`` (for the live display only)."""


@dataclass(frozen=True)
class WorkerConfig:
    """Everything one student run needs; the orchestrator builds it from the spec."""

    runs_dir: str
    """The folder of the experiment's run folders: this run's is ``runs_dir/<student_id>``
    (the run id is the student id). With ``storage``, its name inside the storage URI and
    the node's scratch folder: :data:`~student_worker.run_folder.RUNS`."""
    teacher_address: str
    classroom_id: str
    student_id: str
    learner: LearnerSpec
    budget: int
    """The run's whole budget (env steps; episodes for the toy)."""
    eval_every: int
    checkpoint_every: int
    init_from_run: str | None = None
    """Fine-tune: the first run (its id) whose ``half`` checkpoint this run starts from."""
    milestone_at: int | None = None
    """First runs: at this budget keep a ``half`` checkpoint and export the prior."""
    num_threads: int = 1
    teacher_token: str | None = None
    reconnect_timeout_s: float = 300.0
    """How long to keep retrying a teacher service that went away."""
    rpc_timeout_s: float = 30.0
    tensorboard: bool = True
    """Also write the evaluation scalars as TensorBoard event files under ``tb/``."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form labels copied into ``worker.json`` (condition, seed id)."""
    assessments: bool = False
    """Classroom teaching: take the student's assessments (its plan in the teacher
    service): the pre-test once pre-training is over, the final one when the run's whole
    budget is spent (see :class:`_Assessments`)."""
    storage: str | None = None
    """The experiment's storage URI (:mod:`student_worker.storage`). Then the run folder
    (and a fine-tune's start) is a local copy, in this node's scratch folder, of the run
    in storage."""

    @property
    def run_dir(self) -> str:
        """This run's folder, local layout (with ``storage``: relative to the scratch)."""
        return str(Path(self.runs_dir) / self.student_id)


@dataclass(frozen=True)
class StageResult:
    student_id: str
    episodes: int
    used: int
    """Budget units spent (env steps; episodes for the toy)."""
    score: float
    wall_s: float
    """Seconds this call spent (replay included)."""
    replayed: int
    """Journal rows replayed after a restart."""


def _cut_torn_tail(path: Path) -> None:
    """Truncate a last line left without its newline by a crash mid-write (owner only)."""
    if not path.exists():
        return
    with path.open("r+b") as f:
        data = f.read()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            f.truncate(end)


class StudentWorker:
    """Trains student runs, one call at a time; ``ray.remote(StudentWorker)`` is the actor.

    An actor is a process with torch, gRPC and the env loaded, which takes seconds to
    start: about as long as a whole toy run. So the orchestrator keeps one actor per
    slot and hands it run after run; each :meth:`run` call is self-contained (all its
    state is in the run folder), which is also what lets Ray restart a dead actor and
    retry the call.
    """

    def __init__(self, num_threads: int = 1, uses_torch: bool = True) -> None:
        limit_threads(max(1, num_threads), include_torch=uses_torch)
        if uses_torch:
            from student_worker.heap import retain_freed_heap

            retain_freed_heap()  # SAC's large temporaries stay mapped (see heap.py)
        self.config: WorkerConfig | None = None
        self.folder = RunFolder(".")
        self.store: RunStore | None = None
        """The run in object storage, when the experiment has one."""
        self.init_from: Path | None = None

    def _record_start(self) -> int:
        path = self.folder.worker_record
        attempt, before = 1, {}
        if path.exists():
            try:
                before = json.loads(path.read_text())
                attempt = int(before.get("attempt", 0)) + 1
            except (ValueError, OSError, AttributeError):
                attempt, before = 1, {}
        assert self.config is not None
        moved_from = other_cpu_notice(before.get("hardware"), describe())
        if moved_from:
            print(f"{self.config.student_id}: {moved_from}", file=sys.stderr)
        write_json(
            path,
            {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "node_id": _ray_node_id(),
                # Which CPU (and bf16 units) this attempt ran on: SAC's "auto" precision
                # and the floating-point details follow from it.
                "hardware": describe(),
                **({"previous_hardware": before["hardware"]} if moved_from else {}),
                "attempt": attempt,
                "started": time.time(),
                **self.config.extra,
            },
        )
        return attempt

    # -- the loop ----------------------------------------------------------------------

    def run(self, config: WorkerConfig, stop_at: int) -> StageResult:
        """Train ``config``'s run until ``stop_at`` budget units, resuming from its folder."""
        from teacher_service.client import TeacherClient

        started = time.perf_counter()
        self.config = cfg = config
        self._open_folder(cfg)
        attempt = self._record_start()
        stop_at = min(stop_at, cfg.budget)
        learner, state = self._restore()
        client = TeacherClient(
            cfg.teacher_address, token=cfg.teacher_token, timeout=cfg.rpc_timeout_s
        )
        try:
            # A teacher that learns from value estimates asks the learner (Self-Paced).
            stream = client.episodes(cfg.classroom_id, cfg.student_id, value_fn=learner.values)
            loop = _Loop(self, cfg, learner, state, client, stream, attempt)
            replayed = loop.replay()
            loop.train(stop_at)
            stream.close()
        finally:
            client.close()
        if self.store is not None:  # uploaded at the stage's last checkpoint
            shutil.rmtree(self.folder.path)
            if self.init_from is not None:
                shutil.rmtree(self.init_from.parent)
        return StageResult(
            cfg.student_id,
            state.episodes,
            state.used,
            float("nan") if state.score is None else float(state.score),
            time.perf_counter() - started,
            replayed,
        )

    def _open_folder(self, cfg: WorkerConfig) -> None:
        """The run folder (and a fine-tune's start), local or copied from storage."""
        first = cfg.init_from_run
        if cfg.storage is None:
            self.store = None
            self.folder = RunFolder(cfg.run_dir)
            self.folder.path.mkdir(parents=True, exist_ok=True)
            self.init_from = None if first is None else RunFolder(Path(cfg.runs_dir) / first).half
            return
        storage = Storage(cfg.storage)
        scratch = storage.scratch(_ray_node_id())
        self.folder = RunFolder(scratch / cfg.run_dir)
        self.store = RunStore(storage, cfg.student_id)
        self.store.pull(self.folder)
        self.init_from = None
        if first is not None:  # the first run's half/, copied for this run alone
            start = scratch / "init" / cfg.student_id
            self.init_from = RunStore(storage, first).pull_half(start)

    def _restore(self) -> tuple[Learner, RunState]:
        cfg = self.config
        assert cfg is not None
        folder = self.folder
        learner = make_learner(cfg.learner)
        checkpoint = readable_dir(folder.checkpoint)
        if checkpoint is not None:
            learner.load(checkpoint)
            state = RunState.from_json((checkpoint / RunFolder.STATE).read_text())
            # Metrics after the checkpoint are written again by the replay.
            rows = folder.read_metrics()
            kept = [r for r in rows if r["episodes"] <= state.episodes]
            if len(kept) != len(rows):
                text = "".join(json.dumps(r) + "\n" for r in kept)
                tmp = folder.metrics.with_name(folder.metrics.name + ".tmp")
                tmp.write_text(text)
                os.replace(tmp, folder.metrics)
            return learner, state
        if self.init_from is not None:
            source = readable_dir(self.init_from)
            if source is None:
                raise FileNotFoundError(f"fine-tune checkpoint {self.init_from} is missing")
            learner.load_initial(source)
        for path in (folder.journal, folder.metrics):
            path.unlink(missing_ok=True)
        shutil.rmtree(folder.tensorboard, ignore_errors=True)  # a start before any checkpoint
        state = RunState(
            next_checkpoint=cfg.checkpoint_every, milestone_done=cfg.milestone_at is None
        )
        return learner, state

    def checkpoint(self, learner: Learner, state: RunState) -> None:
        """Replace ``checkpoint/`` with the learner and ``state`` (one directory swap)."""
        path = self.folder.checkpoint
        tmp = fresh_dir(path)
        learner.save(tmp)
        (tmp / RunFolder.STATE).write_text(state.to_json())
        commit_dir(tmp, path)
        if self.store is not None:
            self.store.push(self.folder, state.to_dict())


class _Loop:
    """One call's worth of training: replay the journal, then train live."""

    def __init__(
        self,
        worker: StudentWorker,
        config: WorkerConfig,
        learner: Learner,
        state: RunState,
        client: Any,
        stream: Any,
        attempt: int,
    ) -> None:
        self.worker = worker
        self.cfg = config
        self.learner = learner
        self.state = state
        self.client = client
        self.stream = stream
        # This worker owns the run now: cut what a crash left half-written, so that the
        # next row does not continue a torn line.
        folder = worker.folder
        for path in (folder.journal, folder.metrics):
            _cut_torn_tail(path)
        self.journal = _AppendOnly(folder.journal)
        self.metrics = folder.metrics.open("a")
        self.started = time.time()
        self._progress_at = 0.0
        self.scalars: Any = None
        if config.tensorboard:
            self.scalars = _open_scalars(folder, state, attempt)
        self.assessments = _Assessments(self) if config.assessments else None

    def _retrying(self, call: Any) -> Any:
        """``call()``, retried while the teacher service is unavailable (the project's one
        back-off policy, :mod:`teacher_service.client.retry`), for up to ``reconnect_timeout_s``."""
        from teacher_service.client.retry import Backoff, retry

        backoff = Backoff(
            initial_s=0.2, max_s=5.0, attempts=None, deadline_s=self.cfg.reconnect_timeout_s
        )
        return retry(call, backoff)

    def replay(self) -> int:
        """Re-train on the journal rows after the checkpoint; re-send the last report."""
        state = self.state
        rows = [r for r in self.worker.folder.read_journal() if r["n"] > state.episodes]
        for i, row in enumerate(rows):
            if row["n"] != state.episodes + 1:
                raise RuntimeError(
                    f"{self.worker.folder.journal}: row {row['n']} follows episode "
                    f"{state.episodes}; the journal and the checkpoint disagree"
                )
            task = np.asarray(row["task"], dtype=np.float64)
            _, steps = self.learner.run_episode(task)
            state.episodes = row["n"]
            state.used += steps
            if i + 1 < len(rows):
                nxt = rows[i + 1]
                state.pending = PendingTask(nxt["task_id"], nxt["task"])
            else:  # the replayed episode started where the journalled one did
                self._report(row["task_id"], row["reward"], row["steps"])
            self._after_episode()
        return len(rows)

    def _report(self, task_id: str, reward: float, steps: int) -> None:
        # The task id names the task: the service holds its values, so they are not sent
        # back. Steps and the initial observation: read only by a teacher that learns
        # from value estimates (Self-Paced), whose requests the stream's value_fn answers.
        observation = self.learner.initial_observation()
        issued = self._retrying(
            lambda: self.stream.report(
                task_id, reward, steps=steps, initial_observation=observation
            )
        )
        self.state.pending = PendingTask(issued.task_id, issued.values.tolist())

    def train(self, stop_at: int) -> None:
        state = self.state
        if state.pending is None and state.used < stop_at:
            first = self._retrying(self.stream.first)
            state.pending = PendingTask(first.task_id, first.values.tolist())
            self._evaluate()  # the score before any training
            self.worker.checkpoint(self.learner, state)
        while state.used < stop_at:
            pending = state.pending
            assert pending is not None  # issued above, or with the last acknowledgement
            task = np.asarray(pending.task, dtype=np.float64)
            reward, steps = self.learner.run_episode(task)
            state.episodes += 1
            state.used += steps
            # The row is with the OS before its report goes out (the protocol above).
            line = _journal_line(state.episodes, pending.task_id, pending.task, reward, steps)
            self.journal.append(line)
            if self.worker.store is not None:
                self.worker.store.push_row(state.episodes, line)
            self._report(pending.task_id, reward, steps)
            self._after_episode()
        self._finish(stop_at)

    def _after_episode(self) -> None:
        state, cfg = self.state, self.cfg
        if self.assessments is not None:
            self.assessments.after_episode(state.episodes)
        now = time.monotonic()
        if now - self._progress_at >= PROGRESS_EVERY_S:
            self._progress_at = now
            folder = self.worker.folder
            progress = {"episodes": state.episodes, "used": state.used, "score": state.score}
            write_json(folder.progress, progress)
            if self.worker.store is not None:
                self.worker.store.put_file(folder.progress, "progress.json")
        at_milestone = not state.milestone_done and state.used >= (cfg.milestone_at or 0)
        if state.used >= state.next_eval or at_milestone:
            self._evaluate()
        if at_milestone:
            self._milestone()
        if state.used >= state.next_checkpoint or at_milestone:
            while state.next_checkpoint <= state.used:
                state.next_checkpoint += cfg.checkpoint_every
            self.worker.checkpoint(self.learner, state)

    def _evaluate(self) -> None:
        state = self.state
        scores = self.learner.evaluate()
        state.score = scores["score"]
        state.last_eval_used = state.used
        while state.next_eval <= state.used:
            state.next_eval += self.cfg.eval_every
        row = {"episodes": state.episodes, "used": state.used, "time": time.time(), **scores}
        self.metrics.write(json.dumps(row) + "\n")
        self.metrics.flush()
        if self.scalars is not None:
            for name, value in scores.items():
                self.scalars.add_scalar(f"eval/{name}", value, state.used)
            self.scalars.add_scalar("train/episodes", state.episodes, state.used)
            self.scalars.flush()

    def _milestone(self) -> None:
        """K/2 of a first run: keep the learner for fine-tuning and export the prior."""
        folder = self.worker.folder
        tmp = fresh_dir(folder.half)
        self.learner.save_initial(tmp)
        commit_dir(tmp, folder.half)
        exported = self._retrying(
            lambda: self.client.export_prior(self.cfg.classroom_id, self.cfg.student_id)
        )
        folder.write_prior(exported)
        self.state.milestone_done = True

    def _finish(self, stop_at: int) -> None:
        state = self.state
        if state.used >= stop_at and state.last_eval_used != state.used:
            self._evaluate()  # every stage ends with a score at its stop point
        if self.assessments is not None and state.used >= self.cfg.budget:
            self.assessments.final(state.episodes)
        self.worker.checkpoint(self.learner, state)
        self.journal.close()
        self.metrics.close()
        if self.scalars is not None:
            self.scalars.close()


class _Assessments:
    """A classroom student's assessments (Meta-ACL's AGAIN; docs/classroom-teaching.md).

    The pre-test goes out once the teacher has applied ``pretrain_episodes`` episodes
    (right after that report was acknowledged), the final assessment when the run's
    budget is spent; each is the learner's returns on the plan's pre-test tasks. A kind
    the service already holds is never sent again: a resumed run replays its journal
    past the pre-test, and a SAC learner re-collecting episodes would answer other
    returns (which the service refuses). Each one sent is appended to
    ``assessments.jsonl`` with the elder the service chose (a classroom-again pre-test).
    """

    def __init__(self, loop: _Loop) -> None:
        self.loop = loop
        cfg = loop.cfg
        plan = loop._retrying(lambda: loop.client.assessment_plan(cfg.classroom_id, cfg.student_id))
        self.tasks = plan.tasks
        self.pretrain_episodes = plan.pretrain_episodes
        self.taken = {a.kind for a in plan.taken}

    def after_episode(self, episodes: int) -> None:
        if "pretest" not in self.taken and episodes >= self.pretrain_episodes:
            self._send("pretest", episodes)

    def final(self, episodes: int) -> None:
        if "final" not in self.taken:
            self._send("final", episodes)

    def _send(self, kind: str, episodes: int) -> None:
        loop, cfg = self.loop, self.loop.cfg
        returns = loop.learner.assess(self.tasks)
        ack = loop._retrying(
            lambda: loop.client.report_assessment(
                cfg.classroom_id, cfg.student_id, kind, episodes, returns
            )
        )
        self.taken.add(kind)
        if ack.restart_student:
            # The teacher's restart_after_pretest (off by default): re-initialising the
            # learner would break the exact replay of the journal after a crash.
            print(
                f"{cfg.student_id}: the teacher asks to restart the learner after the "
                "pre-test; this worker keeps training it (not supported)",
                file=sys.stderr,
            )
        choice = ack.choice
        row = {
            "kind": kind,
            "episode": episodes,
            "returns": returns,
            "elder": None if choice is None else choice.elder,
            "neighbours": []
            if choice is None
            else [[n.elder, n.distance, n.score] for n in choice.neighbours],
            "joined_pool": ack.joined_pool,
            "pool_refusal": ack.pool_refusal,
        }
        with loop.worker.folder.assessments.open("a") as f:
            f.write(json.dumps(row) + "\n")


def _open_scalars(folder: RunFolder, state: RunState, attempt: int) -> Any:
    """A tensorboardX writer of a new event file in ``tb/``, for this attempt at the run.

    Each worker call writes its own file; TensorBoard reads a run's files in name order,
    which is start time (seconds), host, then our suffix: the attempt number from
    ``worker.json``, zero-padded, so that two attempts within one second still sort in
    order (and never share a name: tensorboardX would truncate the first file).

    ``purge_step``: the first event of the file tells TensorBoard to drop every earlier
    event at a step after the checkpoint, because the replay redoes those evaluations
    (with equal values for the toy, re-collected ones for SAC); what it shows is then
    what ``metrics.jsonl`` holds, each evaluation once.
    """
    from tensorboardX import SummaryWriter

    return SummaryWriter(
        str(folder.tensorboard),
        purge_step=state.used + 1,
        filename_suffix=f".{attempt:06d}.{os.getpid()}",
        flush_secs=60,  # the worker flushes after each evaluation anyway
    )


class _AppendOnly:
    """A file that rows are appended to with one ``write`` system call each: when
    :meth:`append` returns, the row is with the OS (it survives the process being killed)."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)

    def append(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]

    def close(self) -> None:
        os.close(self._fd)


def _journal_line(n: int, task_id: str, task: list[float], reward: float, steps: int) -> bytes:
    """The journal row ``json.dumps({n, task_id, task, reward, steps}) + "\\n"``, byte for
    byte, formatted directly for the usual types (the toy writes thousands a second)."""
    plain = (
        type(n) is int
        and type(steps) is int
        and type(task_id) is str
        and type(reward) is float
        and math.isfinite(reward)
        and all(type(x) is float and math.isfinite(x) for x in task)
    )
    if not plain:
        row = {"n": n, "task_id": task_id, "task": task, "reward": reward, "steps": steps}
        return (json.dumps(row) + "\n").encode()
    values = ", ".join([repr(x) for x in task])
    return (
        f'{{"n": {n}, "task_id": {_json_string(task_id)}, "task": [{values}], '
        f'"reward": {reward!r}, "steps": {steps}}}\n'
    ).encode()


def _ray_node_id() -> str | None:
    """The Ray node this worker runs on (None outside Ray)."""
    ray = sys.modules.get("ray")  # not imported: not in Ray (and importing it takes a second)
    if ray is None:
        return None
    try:
        if ray.is_initialized():
            return str(ray.get_runtime_context().get_node_id())
    except Exception:  # Ray is optional for the worker loop itself
        return None
    return None
