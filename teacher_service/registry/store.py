"""Durability of the teacher service: one SQLite file, an event log and snapshots.

What is stored (schema version 7):

- ``classrooms``: id and spec (JSON: names, low, high, reward_range).
- ``students``: a never-reused integer key, ids, the teacher spec and the prior it was
  built with (JSON), so that a restart rebuilds exactly the same teacher.
- ``events``: per student, an ordered log (``seq`` = 1, 2, ...) of *issue* events (task
  number, task values, and the client's ``request_id`` if it gave one) and *report*
  events (task number, task, return, and the number of the task issued in the same
  step), *report-and-issue* events (schema 7: a report and the task issued with its
  acknowledgement in one row, which counts as the two events it stands for: its ``seq``
  is the issue's, the report's is one less; ``task`` holds the reported task's values
  then the issued one's), and *assessment* events (classroom teaching: the episode
  count it was taken at in ``task_n``, the returns in ``task``, its kind in
  ``next_n``). ``sample_task`` advances the teacher's RNG, so a restart must re-issue
  in order: replay calls ``sample_task`` for each issue (and checks it reproduces the
  logged task), ``learn_issued`` for each report, and records each assessment (a pre-test may
  switch the teacher).
- ``report_data``: for a student whose teacher learns from value estimates
  (``Teacher.needs_values``: Self-Paced), each report event's episode data: its steps,
  its initial observation, and the value estimates the student answered when that report
  reached an update point, so that replay applies the report exactly as it was applied;
  for a student whose teacher learns from a binary success (``Teacher.reads_success``:
  GoalGAN, Setter-Solver), a row for each report that carried the trainer's ``success``
  (NULL where a row has none). Written in the same transaction as the event; other
  students write none. (The table came without a schema bump, its ``success`` column with
  schema 6.)
- ``snapshots``: the latest ``encode_state`` of each student's teacher (plus its
  outstanding tasks), with the ``seq`` it covers. The registry writes one right after
  every refit or curriculum advance, in the same transaction as the report that caused
  it, so replay never re-runs a refit; and one every ``snapshot_every`` events.
- ``pool``: each classroom's elders (classroom teaching), in the order they joined, each
  frozen as it was then (``Elder.to_dict()`` as JSON), written in the same transaction as
  the assessment event (or the request) that made it join.
- ``pool_versions``: the pools classroom-again students froze, each stored once as the
  positions of its elders in ``pool`` (int64s, in the student's order), written with the
  first student that froze it. Such a student's ``prior`` is a reference (the version
  and its kinds), so a student adds a few bytes, not a copy of the pool, and a restart
  reads each pool version once, however many students froze it (issue 26).

Writes are *group-committed* by the store's one writer thread: :meth:`Store.submit`
queues a write (a list of operations that must commit together) and hands back a
standard future; the writer takes everything queued by the time it is free, runs it as
one transaction (should that fail, the batch is rolled back and re-run one transaction
per write, so that a bad write fails alone) and only then resolves the futures, in
submission order. Nobody acknowledges a write before its future is done. The futures of
an asyncio loop (:meth:`Store.submit_on_loop`) are resolved with one wake-up of that loop
per batch, not one per write.

Durability: WAL mode. With ``sync="normal"`` (the default) a committed transaction
survives the process being killed (``kill -9``): it is in the WAL file, which the OS
holds. Surviving power loss or a kernel crash needs ``sync="full"`` (an fsync per
group commit).
"""

from __future__ import annotations

import asyncio
import fcntl
import functools
import json
import os
import queue
import sqlite3
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from teacher_service.errors import StoreError
from teacher_service.registry.wal_checkpointer import CHECKPOINT_EVERY_S, WalCheckpointer
from teacher_service.teachers.classroom import (
    POOL_FORMAT,
    Elder,
    FrozenPool,
    StoredPrior,
    pool_reference_from_dict,
    stored_prior_from_dict,
)
from teacher_service.threads import name_os_thread

__all__ = [
    "ASSESS",
    "ASSESSMENT_KINDS",
    "ISSUE",
    "REPORT",
    "REPORT_ISSUE",
    "SCHEMA_VERSION",
    "SYNC_MODES",
    "DatabaseInUseError",
    "EventRow",
    "PoolVersionResolver",
    "Store",
    "StudentRow",
]

SCHEMA_VERSION = 7
"""1: the first layout; 2: adds ``events.request_id`` and the students' ``gmm_backend``;
3: pins on older students the teacher defaults they ran with before the reference check;
4: adds the ``pool`` table and assessment events (a server reading version 3 would
skip those events, so it must refuse the file); 5: adds ``pool_versions``, and
classroom-again students refer to one instead of each storing its copy of the pool
(a server reading version 4 could not read those references); 6: adds
``report_data.success``; 7: adds report-and-issue events, one row for a report and the
task issued with it (a server reading version 6 would not know them)
(an older file is migrated in place when opened, one version at a time)."""
ISSUE = 0
REPORT = 1
ASSESS = 2
REPORT_ISSUE = 3
"""A report and the task issued with its acknowledgement, in one row (one event row per
report on the hot path: half the rows the writer inserts; :meth:`Store.ops_report_and_issue`)."""
ASSESSMENT_KINDS = ("pretest", "final")
"""An assessment event's kind is stored as its index here plus one (``next_n``)."""
SYNC_MODES = ("normal", "full")
WRITER_BUSY_TIMEOUT_S = 5.0
"""How long a commit waits for the file's write lock before it fails (and the service
stops: another process holds the file): 50 times what the WAL checkpointer ever holds it."""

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
CREATE TABLE IF NOT EXISTS report_data (
    student_key INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    observation BLOB NOT NULL,
    estimates BLOB,
    success INTEGER,
    PRIMARY KEY (student_key, seq)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS pool (
    classroom_id TEXT NOT NULL,
    position INTEGER NOT NULL,
    student_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    episodes INTEGER NOT NULL,
    elder TEXT NOT NULL,
    PRIMARY KEY (classroom_id, position),
    UNIQUE (classroom_id, student_id)
);
CREATE TABLE IF NOT EXISTS pool_versions (
    classroom_id TEXT NOT NULL,
    version INTEGER NOT NULL,
    positions BLOB NOT NULL,
    PRIMARY KEY (classroom_id, version)
);
"""

Op = tuple[str, Sequence[Any]]

PoolVersionResolver = Callable[[str, int, tuple[str, ...]], FrozenPool]
"""(classroom id, pool version, kinds) -> the frozen pool a student row refers to, or a
``ValueError`` saying why it cannot be had (:meth:`Store.students`)."""

_INSERT_EVENT = "INSERT INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
"""Every event row (issue or report) is written by this one statement, so that the
writer can insert a batch's consecutive events with a few multi-row statements: one
call into SQLite (and one release of the GIL) per statement, not per row."""
_ROWS_PER_INSERT = 256
"""Largest multi-row insert: 8 parameters a row, well below SQLite's 32,766."""


@dataclass(frozen=True)
class StudentRow:
    key: int
    classroom_id: str
    student_id: str
    spec: dict[str, Any]
    prior: StoredPrior | None
    damaged: str = ""
    """Why the stored row cannot be read (its spec or prior is not valid JSON, say):
    then ``spec`` is what could be read (maybe ``{}``) and ``prior`` None. The row is
    left as it is, for a person to repair; the student is served as unavailable."""


@dataclass(frozen=True)
class EventRow:
    seq: int
    kind: int
    task_n: int
    task: np.ndarray
    reward: float | None
    next_n: int | None
    """A report's: the task issued with its acknowledgement. An issue's: the newest task
    number it expired (:meth:`Store.op_issue`)."""
    issued: np.ndarray | None = None
    """A report-and-issue event's issued task (task number ``next_n``); ``task`` is the
    reported one."""


class DatabaseInUseError(StoreError, ValueError):
    """Another process owns the database. (A ``ValueError`` too: at start-up it is a
    usage error, which ``classroom serve`` reports in one line.)"""


def _take_ownership(path: str) -> int:
    """Lock the database file itself for this process, or raise :class:`DatabaseInUseError`.

    A database has one owner: two servers would each keep their own view of it. The
    lock is an exclusive ``flock`` on the file (opened by its resolved path, created empty
    if new, which SQLite takes for a new database), so it belongs to the file, not to a
    name: a symlink or a hard link to it, or a path through a symlinked directory, meets
    the same lock, and there is no lock file to delete or replace under a running owner.
    The kernel releases it when its holder exits, however it ends (``kill -9``
    included), so there is never a stale lock. It does not meet SQLite's own locks
    (``fcntl`` byte ranges): Linux keeps the two kinds apart on local file systems, the
    only ones WAL mode supports. ``<file>.lock`` beside the resolved file holds the
    owner's pid, only to name it in the refusal (deleting it changes nothing).
    """
    real = os.path.realpath(path)
    try:
        fd = os.open(real, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by children
    except OSError as error:
        raise StoreError(f"cannot open the database {path!r}: {error}") from error
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        owner = _owner_of(fd, real)
        os.close(fd)
        raise DatabaseInUseError(
            f"database {path!r} is already in use by another teacher service (pid {owner}); "
            "stop that one first, or serve another --db"
        ) from None
    locked, named = os.fstat(fd), os.stat(real)
    if (locked.st_dev, locked.st_ino) != (named.st_dev, named.st_ino):
        os.close(fd)
        raise StoreError(f"database {path!r} was replaced while it was being opened; retry")
    try:
        with open(real + ".lock", "w") as note:
            note.write(f"{os.getpid()}\n")
    except OSError:
        pass  # only a name for the refusal
    return fd


def _owner_of(fd: int, real: str) -> str:
    """The pid holding the flock on ``fd``'s file (from /proc/locks, else the pid note
    ``<file>.lock``), or ``"unknown"``."""
    status = os.fstat(fd)
    device = f"{os.major(status.st_dev):02x}:{os.minor(status.st_dev):02x}:{status.st_ino}"
    try:
        with open("/proc/locks") as locks:
            for line in locks:
                fields = line.split()
                if fields[1:2] == ["FLOCK"] and len(fields) > 5 and fields[5] == device:
                    return fields[4]
    except OSError:
        pass
    try:
        with open(real + ".lock") as note:
            return note.read(64).strip() or "unknown"
    except OSError:
        return "unknown"


@dataclass(frozen=True)
class _Write:
    """One queued write: its operations and the future to resolve once it committed."""

    ops: list[Op]
    future: Future[None] | asyncio.Future[None]
    loop: asyncio.AbstractEventLoop | None = None
    """Set for an asyncio future: the loop that must resolve it."""


_STOP = None
"""Queued by :meth:`Store.close`: the writer commits what came before, then exits."""


class Store:
    """The SQLite file (or ``":memory:"``) of one teacher service."""

    def __init__(
        self,
        path: str = ":memory:",
        sync: str = "normal",
        max_batch: int = 4096,
        checkpoint_every_s: float = CHECKPOINT_EVERY_S,
    ):
        if sync not in SYNC_MODES:
            raise ValueError(f"sync must be one of {SYNC_MODES}, got {sync!r}")
        self.path = path
        self.sync = sync
        self.max_batch = max_batch
        self._owner = None if path == ":memory:" else _take_ownership(path)
        opened: list[sqlite3.Connection] = []
        self._checkpointer: WalCheckpointer | None = None
        try:
            # The only other holder of this file's write lock is the checkpointer's
            # RESTART, which gives up within its own far shorter timeout
            # (teacher_service/registry/wal_checkpointer.py): a commit never fails for it.
            self._conn = sqlite3.connect(
                path, timeout=WRITER_BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
            )
            opened.append(self._conn)
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute(f"PRAGMA synchronous={sync.upper()}")
            # Checkpoints run on a thread of their own, not inside a commit that every
            # waiting report would wait for (teacher_service/registry/wal_checkpointer.py).
            self._conn.execute("PRAGMA wal_autocheckpoint=0")
            self._conn.executescript(_SCHEMA)
            self._check_schema()
            # Reads (the registry loading students, possibly while the service already
            # writes) use a connection of their own: they see committed data only and
            # never interleave with a write transaction. ":memory:" is one connection.
            self._read_conn = self._conn
            if path != ":memory:":
                self._read_conn = sqlite3.connect(
                    path, isolation_level=None, check_same_thread=False
                )
                opened.append(self._read_conn)
                self._checkpointer = WalCheckpointer(path, checkpoint_every_s)
        except BaseException as error:
            for conn in opened:
                conn.close()
            self._release_ownership()
            if isinstance(error, sqlite3.Error):
                raise StoreError(f"cannot open the database {path!r}: {error}") from error
            raise
        self._queue: queue.SimpleQueue[list[_Write] | None] = queue.SimpleQueue()
        self._from_loops: dict[asyncio.AbstractEventLoop, list[_Write]] = {}
        """Writes submitted on each loop during its current iteration (see
        :meth:`submit_on_loop`); only that loop's thread touches its entry."""
        # Guards only the closed flag against a racing submit (never held for I/O).
        self._closing = threading.Lock()
        self._closed = False
        self._writer = threading.Thread(target=self._write_forever, name="store-writer")
        self._writer.daemon = True  # a killed server loses nothing acknowledged anyway
        self._writer.start()

    def _check_schema(self) -> None:
        row = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if row is None:
            self._conn.execute(
                "INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
            )
        elif int(row[0]) in (1, 2, 3, 4, 5, 6):
            if int(row[0]) == 1:
                self._migrate_from_1()
            if int(row[0]) <= 2:
                self._migrate_from_2()
            # 3 -> 4: the pool table was created above; nothing older refers to it.
            if int(row[0]) == 4:
                self._migrate_from_4()
            if int(row[0]) <= 5:
                self._migrate_from_5()
            self._migrate_from_6()
            self._conn.execute(
                f"UPDATE meta SET value = '{SCHEMA_VERSION}' WHERE key = 'schema_version'"
            )
        elif int(row[0]) != SCHEMA_VERSION:
            raise StoreError(
                f"database {self.path!r} has schema version {row[0]}, "
                f"this server reads version {SCHEMA_VERSION}"
            )

    @contextmanager
    def _migration(self, version: int) -> Iterator[sqlite3.Connection]:
        """One migration step as one transaction: the body's changes and the new schema
        ``version`` commit together, or nothing does (a crash mid-way leaves the old
        schema, migrated again at the next start)."""
        conn = self._conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
            conn.execute(f"UPDATE meta SET value = '{int(version)}' WHERE key = 'schema_version'")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    def _migrate_from_1(self) -> None:
        """Schema 1 -> 2: add ``events.request_id`` (old rows: none), and pin
        ``gmm_backend = "sklearn"`` on students whose teacher fits GMMs, since that is
        what their stored fits and their exact replay were computed with."""
        from teacher_service.teachers.alp_gmm import LEGACY_GMM_BACKEND
        from teacher_service.teachers.factory import teacher_hyperparameters

        def pins(spec: dict[str, Any]) -> dict[str, Any]:
            fits_gmms = "gmm_backend" in teacher_hyperparameters(spec["algorithm"])
            return {"gmm_backend": LEGACY_GMM_BACKEND} if fits_gmms else {}

        with self._migration(2) as conn:
            conn.execute("ALTER TABLE events ADD COLUMN request_id TEXT")
            _pin_hyperparameters(conn, pins)

    def _migrate_from_2(self) -> None:
        """Schema 2 -> 3: students created before the teachers were checked against the
        reference code keep the defaults they ran with (the Oracle's geometry and ``>``,
        IN's window of 50 and ``>=``, AGAIN-R without the stop rule): each
        hyperparameter of ``BEFORE_REFERENCE_CHECK`` they did not set is pinned."""
        from teacher_service.teachers.factory import BEFORE_REFERENCE_CHECK

        with self._migration(3) as conn:
            _pin_hyperparameters(
                conn, lambda spec: BEFORE_REFERENCE_CHECK.get(spec["algorithm"], {})
            )

    def _migrate_from_4(self) -> None:
        """Schema 4 -> 5: each classroom-again student's own copy of its pool becomes a
        reference to a pool version (``pool_versions``), one per distinct list of elders
        (issue 26).

        Exactness first: a copy is replaced only if each of its elders is, character for
        character, the JSON of a readable row of its classroom's pool with the same name
        (what the service always froze: the pool's rows as read back). A copy that differs
        anywhere, or that cannot be read, is left inline as it is (schema 5 still reads
        it), so every student keeps exactly the elders it was added with."""
        with self._migration(5) as conn:
            rows: dict[str, dict[str, tuple[int, str]]] = {}
            for cid, position, sid, text in conn.execute(
                "SELECT classroom_id, position, student_id, elder FROM pool"
            ):
                if _readable_elder(text):
                    rows.setdefault(cid, {})[sid] = (int(position), text)
            versions: dict[tuple[str, tuple[int, ...]], int] = {}
            students = conn.execute(
                "SELECT student_key, classroom_id, prior FROM students WHERE prior IS NOT NULL"
            ).fetchall()
            for key, cid, prior in students:
                positions_kinds = _positions_of_copy(prior, rows.get(cid, {}))
                if positions_kinds is None:
                    continue
                positions, kinds = positions_kinds
                version = versions.get((cid, positions))
                if version is None:
                    version = versions[cid, positions] = 1 + sum(c == cid for c, _ in versions)
                    conn.execute(*Store.op_put_pool_version(cid, version, positions))
                reference = FrozenPool(kinds, (), version).to_dict()
                conn.execute(
                    "UPDATE students SET prior = ? WHERE student_key = ?",
                    (json.dumps(reference), key),
                )

    def _migrate_from_5(self) -> None:
        """Schema 5 -> 6: ``report_data.success`` (a report's success as the trainer gave
        it; every older row: NULL, none given). A store older than 5 may have had its
        ``report_data`` created by this server's schema above, column included."""
        with self._migration(6) as conn:
            columns = {row[1] for row in conn.execute("PRAGMA table_info(report_data)")}
            if "success" not in columns:
                conn.execute("ALTER TABLE report_data ADD COLUMN success INTEGER")

    def _migrate_from_6(self) -> None:
        """Schema 6 -> 7: report-and-issue events (:data:`REPORT_ISSUE`). The rows stored
        so far stay as they are (this server reads both forms); the version changes so
        that a server reading version 6, which would not know the new rows, refuses the
        file."""
        with self._migration(7):
            pass

    # -- writing -------------------------------------------------------------------

    def submit(self, ops: list[Op]) -> Future[None]:
        """Queue ``ops`` to commit together; the future is done once they are committed
        (its exception a :class:`StoreError` if they were not). From any thread.

        Writes commit in the order they were submitted.
        """
        future: Future[None] = Future()
        self._put([_Write(ops, future)])
        return future

    def submit_on_loop(self, ops: list[Op]) -> asyncio.Future[None]:
        """:meth:`submit` for a coroutine: an asyncio future of the running loop.

        The writes of one loop iteration reach the writer together, at the start of the
        next iteration (one wake-up of the writer, not one per write); they commit in the
        order they were submitted.
        """
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        pending = self._from_loops.get(loop)
        if pending is None:
            pending = self._from_loops[loop] = []
            loop.call_soon(self.hand_over, loop)
        pending.append(_Write(ops, future, loop))
        return future

    def hand_over(self, loop: asyncio.AbstractEventLoop) -> None:
        """(On ``loop``.) Pass the writes it submitted so far to the writer now."""
        pending = self._from_loops.pop(loop, None)
        if pending:
            self._put(pending)

    def write(self, ops: list[Op], timeout: float | None = None) -> None:
        """Submit ``ops`` and wait for their commit (a convenience for scripts)."""
        self.submit(ops).result(timeout)

    def _put(self, writes: list[_Write]) -> None:
        with self._closing:
            if not self._closed:
                self._queue.put(writes)
                return
        _resolve_now([(write, StoreError("the store is closed")) for write in writes])

    def _write_forever(self) -> None:
        """The writer thread: take what is queued, commit it as one batch, repeat."""
        name_os_thread()
        stopping = False
        while not stopping:
            writes = self._queue.get()
            batch: list[_Write] = []
            while True:
                if writes is _STOP:
                    stopping = True
                    break
                batch.extend(writes)
                if len(batch) >= self.max_batch:
                    break
                try:
                    writes = self._queue.get_nowait()
                except queue.Empty:
                    break
            if batch:
                _resolve(self._commit(batch))

    def _commit(self, batch: list[_Write]) -> list[tuple[_Write, BaseException | None]]:
        """One transaction for the whole batch; if it fails, one per write to isolate it."""
        try:
            self._transaction([op for write in batch for op in write.ops])
            return [(write, None) for write in batch]
        except sqlite3.Error as error:
            if len(batch) == 1:
                return [(batch[0], _store_error(error))]
        except BaseException as error:  # not an SQLite error: fail the batch, not hang it
            return [(write, _store_error(error)) for write in batch]
        outcome: list[tuple[_Write, BaseException | None]] = []
        for write in batch:
            try:
                self._transaction(write.ops)
                outcome.append((write, None))
            except BaseException as single:
                outcome.append((write, _store_error(single)))
        return outcome

    def _transaction(self, ops: list[Op]) -> None:
        conn = self._conn
        try:
            conn.execute("BEGIN IMMEDIATE")
            rows: list[Sequence[Any]] = []  # consecutive event inserts, run together
            for sql, params in ops:
                if sql is _INSERT_EVENT:
                    rows.append(params)
                    continue
                if rows:
                    _insert_events(conn, rows)
                    rows = []
                conn.execute(sql, params)
            if rows:
                _insert_events(conn, rows)
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise

    def close(self) -> None:
        """Commit everything submitted so far and close the file (blocks until then)."""
        with self._closing:
            if self._closed:
                return
            self._closed = True
            self._queue.put(_STOP)
        self._writer.join()
        if self._checkpointer is not None:
            self._checkpointer.close()
        if self._read_conn is not self._conn:
            self._read_conn.close()
        self._conn.close()
        self._release_ownership()

    def _release_ownership(self) -> None:
        if self._owner is not None:
            os.close(self._owner)  # releases the lock
            self._owner = None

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
            (f"DELETE FROM report_data WHERE student_key IN ({keys})", (classroom_id,)),
            ("DELETE FROM students WHERE classroom_id = ?", (classroom_id,)),
            ("DELETE FROM pool WHERE classroom_id = ?", (classroom_id,)),
            ("DELETE FROM pool_versions WHERE classroom_id = ?", (classroom_id,)),
            ("DELETE FROM classrooms WHERE classroom_id = ?", (classroom_id,)),
        ]

    @staticmethod
    def ops_put_student(row: StudentRow) -> list[Op]:
        prior = None if row.prior is None else json.dumps(row.prior.to_dict())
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
        key: int,
        seq: int,
        task_n: int,
        task: np.ndarray,
        request_id: str | None = None,
        expired_through: int | None = None,
    ) -> Op:
        """An issue event; ``expired_through``: the newest task number this issue expired
        (every outstanding task up to it), kept in the ``next_n`` column, which issue
        events do not otherwise use."""
        blob = task.astype(np.float64).tobytes()
        row = (key, seq, ISSUE, task_n, blob, None, expired_through, request_id or None)
        return (_INSERT_EVENT, row)

    @staticmethod
    def op_report(
        key: int, seq: int, task_n: int, task: np.ndarray, reward: float, next_n: int | None
    ) -> Op:
        blob = task.astype(np.float64).tobytes()
        return (_INSERT_EVENT, (key, seq, REPORT, task_n, blob, reward, next_n, None))

    @staticmethod
    def without_next_task(report: Op) -> Op:
        """A report event (:meth:`op_report`) that names no next task."""
        sql, row = report
        return (sql, (*row[:6], None, None))

    @staticmethod
    def ops_report_and_issue(report: Op, issue: Op) -> list[Op]:
        """The events of a report (:meth:`op_report`) and of the task issued with its
        acknowledgement (:meth:`op_issue`, the next event), as one report-and-issue row
        where the issue has nothing of its own to say (no request id, nothing expired:
        a stream's next task), else as the two rows."""
        key, seq, _, task_n, task, reward, next_n, _ = report[1]
        issue_key, issue_seq, _, issued_n, issued, _, expired_through, request_id = issue[1]
        if (issue_key, issue_seq, issued_n) != (key, seq + 1, next_n):
            raise ValueError("a report-and-issue row joins a report and the issue it answered")
        if expired_through is not None or request_id is not None:
            return [report, issue]
        row = (key, issue_seq, REPORT_ISSUE, task_n, task + issued, reward, next_n, None)
        return [(_INSERT_EVENT, row)]

    @staticmethod
    def op_report_data(
        key: int,
        seq: int,
        steps: int,
        observation: np.ndarray,
        estimates: np.ndarray | None,
        success: bool | None = None,
    ) -> Op:
        """The episode data of report event ``seq`` (a teacher that ``needs_values`` or
        ``reads_success``): its steps, its initial observation, the student's value
        estimates it was applied with (None: none were asked for) and the trainer's
        success (None: not given), in the same write as the event."""
        values = None if estimates is None else estimates.astype(np.float64).tobytes()
        blob = observation.astype(np.float64).tobytes()
        flag = None if success is None else int(bool(success))
        return (
            "INSERT INTO report_data (student_key, seq, steps, observation, estimates, "
            "success) VALUES (?, ?, ?, ?, ?, ?)",
            (key, seq, steps, blob, values, flag),
        )

    @staticmethod
    def op_assess(key: int, seq: int, kind: str, episode: int, returns: np.ndarray) -> Op:
        """An assessment event: its episode in ``task_n``, the returns in ``task``, its
        kind (:data:`ASSESSMENT_KINDS`) in ``next_n``."""
        blob = returns.astype(np.float64).tobytes()
        code = ASSESSMENT_KINDS.index(kind) + 1
        return (_INSERT_EVENT, (key, seq, ASSESS, episode, blob, None, code, None))

    @staticmethod
    def op_join_pool(
        classroom_id: str, position: int, student_id: str, kind: str, episodes: int, elder: Any
    ) -> Op:
        """A pool row; ``elder`` is ``Elder.to_dict()`` or its JSON text already."""
        text = elder if isinstance(elder, str) else json.dumps(elder)
        return (
            "INSERT INTO pool VALUES (?, ?, ?, ?, ?, ?)",
            (classroom_id, position, student_id, kind, episodes, text),
        )

    @staticmethod
    def op_put_pool_version(classroom_id: str, version: int, positions: Sequence[int]) -> Op:
        """A pool version: the positions in ``pool`` of its elders, in order."""
        blob = np.asarray(positions, dtype="<i8").tobytes()
        return ("INSERT INTO pool_versions VALUES (?, ?, ?)", (classroom_id, version, blob))

    @staticmethod
    def op_snapshot(key: int, seq: int, state: bytes) -> Op:
        return ("INSERT OR REPLACE INTO snapshots VALUES (?, ?, ?)", (key, seq, state))

    # -- reading (committed data; one thread at a time: the registry's loader) ---------

    def next_student_key(self) -> int:
        row = self._read_conn.execute(
            "SELECT value FROM meta WHERE key='next_student_key'"
        ).fetchone()
        return 1 if row is None else int(row[0])

    def classrooms(self) -> list[tuple[str, dict[str, Any]]]:
        rows = self._read_conn.execute("SELECT classroom_id, spec FROM classrooms ORDER BY 1")
        return [(cid, json.loads(spec)) for cid, spec in rows]

    def students(self, pool_version: PoolVersionResolver | None = None) -> list[StudentRow]:
        """Every student row, by key. A classroom-again student's prior stored as a
        reference to a pool version is resolved with ``pool_version`` (the registry's
        pools, which read each version once); without it, or where it fails, the row is
        returned ``damaged`` with the reason."""
        rows = self._read_conn.execute(
            "SELECT student_key, classroom_id, student_id, spec, prior FROM students ORDER BY 1"
        )
        return [
            _student_row(key, cid, sid, spec, prior, pool_version)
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

    def report_data_after(
        self, key: int, seq: int
    ) -> dict[int, tuple[int, np.ndarray, np.ndarray | None, bool | None]]:
        """The episode data of a student's report events after event ``seq``, by event:
        (steps, initial observation, value estimates or None, success or None)."""
        rows = self._read_conn.execute(
            "SELECT seq, steps, observation, estimates, success FROM report_data "
            "WHERE student_key = ? AND seq > ? ORDER BY seq",
            (key, seq),
        ).fetchall()
        return {
            int(s): (
                int(steps),
                np.frombuffer(observation, dtype=np.float64).copy(),
                None if values is None else np.frombuffer(values, dtype=np.float64).copy(),
                None if success is None else bool(success),
            )
            for s, steps, observation, values, success in rows
        }

    def last_reports(self, key: int, limit: int) -> list[EventRow]:
        """The ``limit`` latest report events of a student, oldest first."""
        rows = self._read_conn.execute(
            "SELECT seq, kind, task_n, task, reward, next_n FROM events "
            "WHERE student_key = ? AND kind IN (?, ?) ORDER BY seq DESC LIMIT ?",
            (key, REPORT, REPORT_ISSUE, limit),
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

    def assessments(self, key: int, through: int) -> list[EventRow]:
        """A student's assessment events up to event ``through``, oldest first."""
        rows = self._read_conn.execute(
            "SELECT seq, kind, task_n, task, reward, next_n FROM events "
            "WHERE student_key = ? AND kind = ? AND seq <= ? ORDER BY seq",
            (key, ASSESS, through),
        ).fetchall()
        return [_event(row) for row in rows]

    def pool(self) -> list[tuple[str, int, str, str, int, Any]]:
        """Every pool row (classroom id, position, student id, kind, episodes, elder),
        by classroom then position; an elder that is not valid JSON is returned as None."""
        rows = self._read_conn.execute(
            "SELECT classroom_id, position, student_id, kind, episodes, elder FROM pool "
            "ORDER BY classroom_id, position"
        ).fetchall()
        result = []
        for cid, position, sid, kind, episodes, elder in rows:
            try:
                value = json.loads(elder)
            except (TypeError, ValueError):
                value = None
            result.append((str(cid), int(position), str(sid), str(kind), int(episodes), value))
        return result

    def pool_versions(self) -> list[tuple[str, int, tuple[int, ...] | None]]:
        """Every pool version (classroom id, version, positions of its elders in order),
        by classroom then version; positions that cannot be read are None."""
        rows = self._read_conn.execute(
            "SELECT classroom_id, version, positions FROM pool_versions ORDER BY 1, 2"
        ).fetchall()
        result = []
        for cid, version, blob in rows:
            positions = None
            if isinstance(blob, bytes) and len(blob) % 8 == 0:
                positions = tuple(np.frombuffer(blob, dtype="<i8").tolist())
            result.append((str(cid), int(version), positions))
        return result

    def integrity_check(self) -> str:
        return str(self._conn.execute("PRAGMA integrity_check").fetchone()[0])


def _pin_hyperparameters(
    conn: sqlite3.Connection, pins_for: Callable[[dict[str, Any]], dict[str, Any]]
) -> None:
    """Pin on every readable student the hyperparameters ``pins_for(its spec)`` names and
    it did not set (a migration keeping the defaults a stored student ran with). A damaged
    spec is left as it is: the student is served as unavailable."""
    for key, spec_json in conn.execute("SELECT student_key, spec FROM students").fetchall():
        spec = _readable_spec(spec_json)
        if spec is None:
            continue
        hyper = spec.setdefault("hyperparameters", {})
        missing = {k: v for k, v in pins_for(spec).items() if k not in hyper}
        if missing:
            hyper.update(missing)
            conn.execute(
                "UPDATE students SET spec = ? WHERE student_key = ?", (json.dumps(spec), key)
            )


def _readable_spec(spec_json: Any) -> dict[str, Any] | None:
    """A stored teacher spec with an algorithm, or None if it cannot be read."""
    try:
        spec = json.loads(spec_json)
    except (TypeError, ValueError):
        return None
    return spec if isinstance(spec, dict) and isinstance(spec.get("algorithm"), str) else None


def _readable_elder(text: Any) -> bool:
    """Whether a pool row's elder parses (as the registry's pools would read it)."""
    try:
        Elder.from_dict(json.loads(text))
    except (TypeError, ValueError, KeyError, OverflowError):
        return False
    return True


def _positions_of_copy(
    prior: Any, rows: dict[str, tuple[int, str]]
) -> tuple[tuple[int, ...], tuple[str, ...]] | None:
    """(positions in the pool, kinds) of a schema-4 classroom-again student's own copy of
    its pool, if every elder of it is the JSON of the readable pool row of its name; None
    for any other prior, or a copy that differs (it is then kept inline)."""
    try:
        data = json.loads(prior)
    except (TypeError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != POOL_FORMAT:
        return None
    kinds, elders = data.get("kinds"), data.get("elders")
    if not isinstance(kinds, list) or not all(isinstance(k, str) for k in kinds):
        return None
    if not isinstance(elders, list) or not elders:
        return None
    positions = []
    for elder in elders:
        name = elder.get("name") if isinstance(elder, dict) else None
        row = rows.get(name) if isinstance(name, str) else None
        if row is None or json.dumps(elder) != row[1]:
            return None
        positions.append(row[0])
    return tuple(positions), tuple(kinds)


def _student_row(
    key: int,
    cid: str,
    sid: str,
    spec: Any,
    prior: Any,
    pool_version: PoolVersionResolver | None = None,
) -> StudentRow:
    """A stored student's row; one that cannot be decoded is returned ``damaged``."""
    try:
        spec_value = json.loads(spec)
        if not isinstance(spec_value, dict):
            raise ValueError(f"a JSON {type(spec_value).__name__}, not an object")
    except (TypeError, ValueError) as error:
        return StudentRow(
            key, cid, sid, {}, None, f"its stored teacher spec is unreadable: {error}"
        )
    try:
        prior_value: StoredPrior | None = None
        if prior is not None:
            data = json.loads(prior)
            reference = pool_reference_from_dict(data)
            if reference is None:
                prior_value = stored_prior_from_dict(data)
            elif pool_version is None:
                raise ValueError("it refers to a pool version, and no pool was given to read")
            else:
                prior_value = pool_version(cid, *reference)
    except (TypeError, ValueError) as error:
        return StudentRow(
            key, cid, sid, spec_value, None, f"its stored prior is unreadable: {error}"
        )
    return StudentRow(key, cid, sid, spec_value, prior_value)


def _event(row: tuple[Any, ...]) -> EventRow:
    seq, kind, task_n, task, reward, next_n = row
    values = np.frombuffer(task, dtype=np.float64).copy()
    issued = None
    if int(kind) == REPORT_ISSUE:  # the reported task's values, then the issued one's
        values, issued = np.split(values, 2)
    return EventRow(
        int(seq),
        int(kind),
        int(task_n),
        values,
        None if reward is None else float(reward),
        None if next_n is None else int(next_n),
        issued,
    )


def _store_error(error: BaseException) -> StoreError:
    return StoreError(f"the store could not commit: {error}")


def _resolve(outcome: list[tuple[_Write, BaseException | None]]) -> None:
    """(The writer thread.) Finish each write's future; asyncio futures on their loop,
    with one ``call_soon_threadsafe`` per loop for the whole batch."""
    by_loop: dict[asyncio.AbstractEventLoop, list[tuple[_Write, BaseException | None]]] = {}
    for write, error in outcome:
        if write.loop is None:
            _finish(write, error)
        else:
            by_loop.setdefault(write.loop, []).append((write, error))
    for loop, writes in by_loop.items():
        try:
            loop.call_soon_threadsafe(_resolve_now, writes)
        except RuntimeError:  # the loop is closed: nobody waits for these any more
            pass


def _resolve_now(outcome: list[tuple[_Write, BaseException | None]]) -> None:
    for write, error in outcome:
        _finish(write, error)


def _finish(write: _Write, error: BaseException | None) -> None:
    future = write.future
    if future.done():  # an asyncio future whose call was cancelled meanwhile
        return
    if error is None:
        future.set_result(None)
    else:
        future.set_exception(error)


def _insert_events(conn: sqlite3.Connection, rows: list[Sequence[Any]]) -> None:
    """Insert ``rows`` (in order) with multi-row statements of 256, 128, ..., 1 rows
    (a few distinct statements, so that SQLite's statement cache keeps them all)."""
    start = 0
    size = _ROWS_PER_INSERT
    while start < len(rows):
        while size > len(rows) - start:
            size //= 2
        chunk = rows[start : start + size]
        conn.execute(_multi_row_insert(size), [value for row in chunk for value in row])
        start += size


@functools.cache
def _multi_row_insert(rows: int) -> str:
    return "INSERT INTO events VALUES " + ", ".join(["(?, ?, ?, ?, ?, ?, ?, ?)"] * rows)
