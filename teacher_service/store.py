"""Durability of the teacher service: one SQLite file, an event log and snapshots.

What is stored (schema version 3):

- ``classrooms``: id and spec (JSON: names, low, high, reward_range).
- ``students``: a never-reused integer key, ids, the teacher spec and the prior it was
  built with (JSON), so that a restart rebuilds exactly the same teacher.
- ``events``: per student, an ordered log (``seq`` = 1, 2, ...) of *issue* events (task
  number, task values, and the client's ``request_id`` if it gave one) and *report*
  events (task number, task, return, and the number of the task issued in the same
  step). ``sample_task`` advances the teacher's RNG, so a restart must re-issue in order:
  replay calls ``sample_task`` for each issue (and checks it reproduces the logged task)
  and ``update`` for each report.
- ``snapshots``: the latest ``encode_state`` of each student's teacher (plus its
  outstanding tasks), with the ``seq`` it covers. The registry writes one right after
  every refit or curriculum advance, in the same transaction as the report that caused
  it, so replay never re-runs a refit; and one every ``snapshot_every`` events.

Writes are *group-committed*: whichever waiting request thread (or the committer thread
of the asyncio server, or its event loop: :meth:`Store.commit_pending`) holds the lead
takes every pending write, runs them in one
transaction (should one write fail, the batch is rolled back and re-run one transaction
per write, so that a bad write fails alone) and only then wakes their callers. A caller
acknowledges nothing before its ticket is done (:meth:`Ticket.wait`, or its callback).

Durability: WAL mode. With ``sync="normal"`` (the default) a committed transaction
survives the process being killed (``kill -9``): it is in the WAL file, which the OS
holds. Surviving power loss or a kernel crash needs ``sync="full"`` (an fsync per
group commit).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from teacher_service.errors import StoreError

__all__ = [
    "ISSUE",
    "REPORT",
    "SCHEMA_VERSION",
    "SYNC_MODES",
    "EventRow",
    "Store",
    "StudentRow",
    "Ticket",
]

SCHEMA_VERSION = 3
"""1: the first layout; 2: adds ``events.request_id`` and the students' ``gmm_backend``;
3: pins on older students the teacher defaults they ran with before the reference check
(an older file is migrated in place when opened, one version at a time)."""
ISSUE = 0
REPORT = 1
SYNC_MODES = ("normal", "full")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS classrooms (
    classroom_id TEXT PRIMARY KEY,
    spec TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS students (
    student_key INTEGER PRIMARY KEY,
    classroom_id TEXT NOT NULL,
    student_id TEXT NOT NULL,
    spec TEXT NOT NULL,
    prior TEXT,
    UNIQUE (classroom_id, student_id)
);
CREATE TABLE IF NOT EXISTS events (
    student_key INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    kind INTEGER NOT NULL,
    task_n INTEGER NOT NULL,
    task BLOB NOT NULL,
    reward REAL,
    next_n INTEGER,
    request_id TEXT,
    PRIMARY KEY (student_key, seq)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS snapshots (
    student_key INTEGER PRIMARY KEY,
    seq INTEGER NOT NULL,
    state BLOB NOT NULL
);
"""

Op = tuple[str, Sequence[Any]]


@dataclass(frozen=True)
class StudentRow:
    key: int
    classroom_id: str
    student_id: str
    spec: dict[str, Any]
    prior: dict[str, Any] | None


@dataclass(frozen=True)
class EventRow:
    seq: int
    kind: int
    task_n: int
    task: np.ndarray
    reward: float | None
    next_n: int | None


class Ticket:
    """A queued write; :meth:`wait` returns once it is committed, or raises.

    Only the thread that submitted a ticket waits on it; callers that cannot block (the
    asyncio server) register :meth:`add_done_callback` instead and rely on the store's
    committer thread (:meth:`Store.start_committer`).
    """

    __slots__ = ("_callbacks", "_event", "_promoted", "_store", "done", "error", "ops", "waiting")

    def __init__(self, store: Store, ops: list[Op]) -> None:
        self._store = store
        self.ops = ops
        self.error: BaseException | None = None
        self.done = False
        self.waiting = False
        self._promoted = False
        self._event: threading.Event | None = None  # made by the first waiting thread
        self._callbacks: list[Callable[[], None]] = []

    def wait(self, timeout: float | None = None) -> None:
        deadline = None if timeout is None else time.monotonic() + timeout
        store = self._store
        while True:
            with store._lock:
                if self.done:
                    break
                if self._event is None:
                    self._event = threading.Event()
                if store._committing and not self._promoted:
                    self.waiting = True
                    lead = False
                else:  # nobody commits, or the last leader handed over to us
                    store._committing = True
                    self._promoted = False
                    self._event.clear()
                    lead = True
                event = self._event
            if lead:
                store._lead()
                continue
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not event.wait(remaining):
                raise StoreError(f"the store did not commit within {timeout} s")
        self.raise_error()

    def raise_error(self) -> None:
        """Raise :class:`StoreError` if this (finished) write failed."""
        if self.error is not None:
            raise StoreError(f"the store could not commit: {self.error}") from self.error

    def add_done_callback(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` once the write is finished (now, if it already is).

        It runs in the committing thread: keep it short (e.g. ``call_soon_threadsafe``).
        """
        with self._store._lock:
            if not self.done:
                self._callbacks.append(callback)
                return
        callback()

    def _finish(self, error: BaseException | None = None) -> None:
        with self._store._lock:
            self.error = error
            self.done = True
            callbacks, self._callbacks = self._callbacks, []
            event = self._event
        if event is not None:
            event.set()
        for callback in callbacks:
            callback()


class Store:
    """The SQLite file (or ``":memory:"``) of one teacher service."""

    def __init__(self, path: str = ":memory:", sync: str = "normal", max_batch: int = 4096):
        if sync not in SYNC_MODES:
            raise ValueError(f"sync must be one of {SYNC_MODES}, got {sync!r}")
        self.path = path
        self.sync = sync
        self.max_batch = max_batch
        try:
            self._conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute(f"PRAGMA synchronous={sync.upper()}")
            self._conn.executescript(_SCHEMA)
            self._check_schema()
            # Reads (the registry loading students, possibly while the service already
            # writes) use a connection of their own: they see committed data only and
            # never interleave with a write transaction. ":memory:" is one connection.
            self._read_conn = (
                self._conn
                if path == ":memory:"
                else sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            )
        except sqlite3.Error as error:
            raise StoreError(f"cannot open the database {path!r}: {error}") from error
        # Group commit without a writer thread (leader/follower): a thread that waits
        # while no commit runs becomes the leader and commits everything pending in its own
        # thread; threads that wait meanwhile sleep, and one of them leads the next
        # batch. Uncontended, a write costs no thread hand-off; under load, one
        # transaction carries many writes.
        self._lock = threading.Lock()
        self._work = threading.Condition(self._lock)
        self._pending: list[Ticket] = []
        self._committing = False
        self._closed = False
        self._committer: threading.Thread | None = None
        self._read_lock = threading.Lock()  # one reader at a time on the read connection

    def start_committer(self) -> None:
        """Also commit from a background thread, whenever writes wait and nobody commits.

        Needed by callers that submit and do not :meth:`Ticket.wait` (the asyncio server
        awaits a done-callback instead); threads that do wait still lead as before.
        """
        with self._lock:
            if self._committer is not None or self._closed:
                return
            self._committer = threading.Thread(
                target=self._commit_forever, name="store-committer", daemon=True
            )
        self._committer.start()

    def _commit_forever(self) -> None:
        while True:
            with self._lock:
                while (not self._pending or self._committing) and not self._closed:
                    self._work.wait()
                if self._closed:
                    return  # close() commits whatever is left
                self._committing = True
            try:
                self._lead()
            except Exception:  # already reported to the batch's callers; keep committing
                continue

    def _check_schema(self) -> None:
        row = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if row is None:
            self._conn.execute(
                "INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
            )
        elif int(row[0]) in (1, 2):
            if int(row[0]) == 1:
                self._migrate_from_1()
            self._migrate_from_2()
        elif int(row[0]) != SCHEMA_VERSION:
            raise StoreError(
                f"database {self.path!r} has schema version {row[0]}, "
                f"this server reads version {SCHEMA_VERSION}"
            )

    def _migrate_from_1(self) -> None:
        """Schema 1 -> 2, in one transaction: add ``events.request_id`` (old rows: none),
        and pin ``gmm_backend = "sklearn"`` on students whose teacher fits GMMs, since
        that is what their stored fits and their exact replay were computed with."""
        from teacher_service.teachers.alp_gmm import LEGACY_GMM_BACKEND
        from teacher_service.teachers.factory import teacher_hyperparameters

        conn = self._conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute("ALTER TABLE events ADD COLUMN request_id TEXT")
            students = conn.execute("SELECT student_key, spec FROM students").fetchall()
            for key, spec_json in students:
                spec = json.loads(spec_json)
                hyper = spec.setdefault("hyperparameters", {})
                fits_gmms = "gmm_backend" in teacher_hyperparameters(spec["algorithm"])
                if fits_gmms and "gmm_backend" not in hyper:
                    hyper["gmm_backend"] = LEGACY_GMM_BACKEND
                    conn.execute(
                        "UPDATE students SET spec = ? WHERE student_key = ?",
                        (json.dumps(spec), key),
                    )
            conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    def _migrate_from_2(self) -> None:
        """Schema 2 -> 3, in one transaction: students created before the teachers were
        checked against the reference code keep the defaults they ran with (the Oracle's
        geometry and ``>``, IN's window of 50 and ``>=``, AGAIN-R without the stop rule):
        each hyperparameter of ``BEFORE_REFERENCE_CHECK`` they did not set is pinned."""
        from teacher_service.teachers.factory import BEFORE_REFERENCE_CHECK

        conn = self._conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            students = conn.execute("SELECT student_key, spec FROM students").fetchall()
            for key, spec_json in students:
                spec = json.loads(spec_json)
                hyper = spec.setdefault("hyperparameters", {})
                pins = BEFORE_REFERENCE_CHECK.get(spec["algorithm"], {})
                missing = {k: v for k, v in pins.items() if k not in hyper}
                if missing:
                    hyper.update(missing)
                    conn.execute(
                        "UPDATE students SET spec = ? WHERE student_key = ?",
                        (json.dumps(spec), key),
                    )
            conn.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    # -- writing -------------------------------------------------------------------

    def submit(self, ops: list[Op], wake: bool = True) -> Ticket:
        """Queue ``ops`` to run in order, atomically; the caller must :meth:`Ticket.wait`.

        Writes commit in the order they were submitted; an empty ``ops`` is a barrier
        (done once everything submitted before it is committed). ``wake=False`` leaves
        the committer thread asleep: the caller promises :meth:`commit_pending` soon.
        """
        ticket = Ticket(self, ops)
        with self._lock:
            closed = self._closed
            if not closed:
                self._pending.append(ticket)
                if wake:
                    self._work.notify()
        if closed:
            ticket._finish(StoreError("the store is closed"))
        return ticket

    def commit_pending(self) -> None:
        """Commit every pending write in this thread, unless a commit runs elsewhere now
        (that one hands what is left to the next leader or the committer thread)."""
        with self._lock:
            if self._committing or not self._pending:
                return
            self._committing = True
        try:
            self._lead()
        except Exception:  # already reported to the batch's callers
            pass

    def write(self, ops: list[Op], timeout: float | None = None) -> None:
        self.submit(ops).wait(timeout)

    def _lead(self) -> None:
        with self._lock:
            batch = self._pending[: self.max_batch]
            del self._pending[: self.max_batch]
        try:
            self._commit(batch)
        except BaseException as error:  # not an SQLite error: fail the batch, not hang it
            for ticket in batch:
                if not ticket.done:
                    ticket._finish(error)
            raise
        finally:
            with self._lock:
                # Hand the lead to a thread already waiting on a pending write, if any;
                # otherwise the next thread to wait takes it.
                successor = next((t for t in self._pending if t.waiting), None)
                if successor is not None:
                    successor._promoted = True
                    assert successor._event is not None  # made before it set waiting
                    successor._event.set()
                else:
                    self._committing = False
                    if self._pending:
                        self._work.notify()  # the committer: writes arrived meanwhile

    def _commit(self, batch: list[Ticket]) -> None:
        """One transaction for the whole batch; if it fails, one per write to isolate it."""
        try:
            self._transaction([op for ticket in batch for op in ticket.ops])
        except sqlite3.Error as error:
            if len(batch) == 1:
                batch[0]._finish(error)
                return
            for ticket in batch:
                try:
                    self._transaction(ticket.ops)
                except sqlite3.Error as single:
                    ticket._finish(single)
                else:
                    ticket._finish()
            return
        for ticket in batch:
            ticket._finish()

    def _transaction(self, ops: list[Op]) -> None:
        conn = self._conn
        try:
            conn.execute("BEGIN IMMEDIATE")
            for sql, params in ops:
                conn.execute(sql, params)
            conn.execute("COMMIT")
        except sqlite3.Error:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise

    def close(self) -> None:
        """Commit everything submitted so far and close the file."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._work.notify_all()
            committer = self._committer
        if committer is not None:
            committer.join()
        while True:
            with self._lock:
                if not self._committing:
                    if not self._pending:
                        break
                    self._committing = True
                    lead = True
                else:
                    lead = False
            if lead:
                self._lead()
            else:
                time.sleep(0.001)
        with self._read_lock:
            if self._read_conn is not self._conn:
                self._read_conn.close()
        self._conn.close()

    # -- operations (to pass to submit) ----------------------------------------------

    @staticmethod
    def op_put_classroom(classroom_id: str, spec: dict[str, Any]) -> Op:
        return ("INSERT INTO classrooms VALUES (?, ?)", (classroom_id, json.dumps(spec)))

    @staticmethod
    def ops_delete_classroom(classroom_id: str) -> list[Op]:
        keys = "SELECT student_key FROM students WHERE classroom_id = ?"
        return [
            (f"DELETE FROM events WHERE student_key IN ({keys})", (classroom_id,)),
            (f"DELETE FROM snapshots WHERE student_key IN ({keys})", (classroom_id,)),
            ("DELETE FROM students WHERE classroom_id = ?", (classroom_id,)),
            ("DELETE FROM classrooms WHERE classroom_id = ?", (classroom_id,)),
        ]

    @staticmethod
    def ops_put_student(row: StudentRow) -> list[Op]:
        prior = None if row.prior is None else json.dumps(row.prior)
        return [
            (
                "INSERT INTO students VALUES (?, ?, ?, ?, ?)",
                (row.key, row.classroom_id, row.student_id, json.dumps(row.spec), prior),
            ),
            (
                "INSERT INTO meta VALUES ('next_student_key', ?) "
                "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                (str(row.key + 1),),
            ),
        ]

    @staticmethod
    def op_issue(
        key: int, seq: int, task_n: int, task: np.ndarray, request_id: str | None = None
    ) -> Op:
        return (
            "INSERT INTO events VALUES (?, ?, ?, ?, ?, NULL, NULL, ?)",
            (key, seq, ISSUE, task_n, task.astype(np.float64).tobytes(), request_id or None),
        )

    @staticmethod
    def op_report(
        key: int, seq: int, task_n: int, task: np.ndarray, reward: float, next_n: int | None
    ) -> Op:
        return (
            "INSERT INTO events VALUES (?, ?, ?, ?, ?, ?, ?, NULL)",
            (key, seq, REPORT, task_n, task.astype(np.float64).tobytes(), reward, next_n),
        )

    @staticmethod
    def op_snapshot(key: int, seq: int, state: bytes) -> Op:
        return ("INSERT OR REPLACE INTO snapshots VALUES (?, ?, ?)", (key, seq, state))

    # -- reading (committed data; the caller holds :meth:`reading`) --------------------

    @contextmanager
    def reading(self) -> Iterator[None]:
        """Hold the read connection for a sequence of reads (one thread at a time)."""
        with self._read_lock:
            yield

    def next_student_key(self) -> int:
        row = self._read_conn.execute(
            "SELECT value FROM meta WHERE key='next_student_key'"
        ).fetchone()
        return 1 if row is None else int(row[0])

    def classrooms(self) -> list[tuple[str, dict[str, Any]]]:
        rows = self._read_conn.execute("SELECT classroom_id, spec FROM classrooms ORDER BY 1")
        return [(cid, json.loads(spec)) for cid, spec in rows]

    def students(self) -> list[StudentRow]:
        rows = self._read_conn.execute(
            "SELECT student_key, classroom_id, student_id, spec, prior FROM students ORDER BY 1"
        )
        return [
            StudentRow(
                key, cid, sid, json.loads(spec), None if prior is None else json.loads(prior)
            )
            for key, cid, sid, spec, prior in rows
        ]

    def snapshot(self, key: int) -> tuple[int, bytes] | None:
        row = self._read_conn.execute(
            "SELECT seq, state FROM snapshots WHERE student_key = ?", (key,)
        ).fetchone()
        return None if row is None else (int(row[0]), bytes(row[1]))

    def events_after(self, key: int, seq: int) -> list[EventRow]:
        rows = self._read_conn.execute(
            "SELECT seq, kind, task_n, task, reward, next_n FROM events "
            "WHERE student_key = ? AND seq > ? ORDER BY seq",
            (key, seq),
        ).fetchall()
        return [_event(row) for row in rows]

    def last_reports(self, key: int, limit: int) -> list[EventRow]:
        """The ``limit`` latest report events of a student, oldest first."""
        rows = self._read_conn.execute(
            "SELECT seq, kind, task_n, task, reward, next_n FROM events "
            "WHERE student_key = ? AND kind = ? ORDER BY seq DESC LIMIT ?",
            (key, REPORT, limit),
        ).fetchall()
        return [_event(row) for row in reversed(rows)]

    def last_requests(self, key: int, limit: int) -> list[tuple[str, EventRow]]:
        """The ``limit`` latest issue events of a student that carry a request id, oldest
        first, with that id."""
        rows = self._read_conn.execute(
            "SELECT seq, kind, task_n, task, reward, next_n, request_id FROM events "
            "WHERE student_key = ? AND kind = ? AND request_id IS NOT NULL "
            "ORDER BY seq DESC LIMIT ?",
            (key, ISSUE, limit),
        ).fetchall()
        return [(str(row[-1]), _event(row[:-1])) for row in reversed(rows)]

    def last_seq(self, key: int) -> int:
        row = self._read_conn.execute(
            "SELECT MAX(seq) FROM events WHERE student_key = ?", (key,)
        ).fetchone()
        return 0 if row[0] is None else int(row[0])

    def integrity_check(self) -> str:
        return str(self._conn.execute("PRAGMA integrity_check").fetchone()[0])


def _event(row: tuple[Any, ...]) -> EventRow:
    seq, kind, task_n, task, reward, next_n = row
    return EventRow(
        int(seq),
        int(kind),
        int(task_n),
        np.frombuffer(task, dtype=np.float64).copy(),
        None if reward is None else float(reward),
        None if next_n is None else int(next_n),
    )
