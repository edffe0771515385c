"""The store and the registry: group commit, restart from snapshot + log, idempotent reports."""

from __future__ import annotations

import json
import sqlite3
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teacher_service.errors import AlreadyExistsError, DataLossError, NotFoundError, StoreError
from teacher_service.models import ClassroomSpec, TeacherSpec
from teacher_service.registry import BlockingRegistry, Limits
from teacher_service.registry.store import ISSUE, REPORT, REPORT_ISSUE, SCHEMA_VERSION, Store
from teacher_service.teachers.base import EpisodeData
from tests.teacher_service.conftest import same_state

SPEC = ClassroomSpec("room", ("height", "spacing"), (0.0, 0.0), (3.0, 6.0), (0.0, 1.0))
# Small fits so that refits (and snapshots) happen within a few dozen episodes.
FAST_ALP_GMM = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}


def reward_of(task: np.ndarray) -> float:
    """A deterministic toy return: high near (1, 3)."""
    return float(np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


def first_prior() -> dict[str, Any]:
    registry = BlockingRegistry(Store(":memory:"))
    registry.create_classroom(SPEC)
    registry.add_student("room", "first", TeacherSpec("alp-gmm", 5, FAST_ALP_GMM))
    task = registry.sample_task("room", "first")
    for _ in range(120):
        ack = registry.report_episode(
            "room", "first", task.task_id, reward_of(task.values), None, True
        )
        assert ack.next is not None
        task = ack.next
    prior = registry.export_prior("room", "first")
    registry.close()
    return prior


STUDENTS: list[tuple[str, TeacherSpec, bool]] = [
    ("alp", TeacherSpec("alp-gmm", 1, FAST_ALP_GMM), False),
    ("rand", TeacherSpec("random", 2), False),
    (
        "oracle",
        TeacherSpec("oracle", 3, {"window": 5, "n_steps": 4, "reward_threshold": 0.01}),
        False,
    ),
    ("inr", TeacherSpec("in-r", 4, {"update_rate": 10, "reward_window": 5}), True),
    ("again", TeacherSpec("again-t", 6, {"update_rate": 15, **FAST_ALP_GMM}), True),
]


def populate(registry: BlockingRegistry, prior: dict[str, Any]) -> None:
    registry.create_classroom(SPEC)
    for sid, spec, with_prior in STUDENTS:
        registry.add_student("room", sid, spec, prior=prior if with_prior else None)


def script(registry: BlockingRegistry, steps: range, log: list[Any]) -> None:
    """A deterministic mix: several tasks outstanding, reports out of order, duplicates."""
    for step in steps:
        for sid, _, _ in STUDENTS:
            a = registry.sample_task("room", sid)
            b = registry.sample_task("room", sid)
            ack = registry.report_episode("room", sid, b.task_id, reward_of(b.values), None, True)
            registry.report_episode("room", sid, b.task_id, reward_of(b.values))  # a retry
            registry.report_episode("room", sid, a.task_id, reward_of(a.values) + 0.01 * step)
            assert ack.next is not None
            c = ack.next
            registry.report_episode("room", sid, c.task_id, reward_of(c.values))
            log.append((sid, a.task_id, a.values.tolist(), b.values.tolist(), c.values.tolist()))


def curricula(registry: BlockingRegistry) -> list[Any]:
    out = []
    for sid, _, _ in STUDENTS:
        view = registry.curriculum("room", sid, recent_limit=50)
        out.append((view.state, view.version, view.tasks_issued, view.recent_rewards.tolist()))
    return out


def assert_same_curricula(live: BlockingRegistry, reference: BlockingRegistry) -> None:
    for live_view, reference_view in zip(curricula(live), curricula(reference), strict=True):
        assert same_state(live_view[0], reference_view[0])
        assert live_view[1:] == reference_view[1:]


@pytest.fixture(scope="module")
def prior() -> dict[str, Any]:
    return first_prior()


def test_restart_continues_exactly_as_if_never_stopped(tmp_path: Path, prior: dict) -> None:
    db = str(tmp_path / "service.db")
    reference = BlockingRegistry(Store(":memory:"))
    populate(reference, prior)
    expected: list[Any] = []
    script(reference, range(40), expected)

    live = BlockingRegistry(Store(db), Limits(snapshot_every=37))
    populate(live, prior)
    got: list[Any] = []
    script(live, range(17), got)
    live.close()
    for cut in (29, 40):  # two restarts, each mid-way between refits
        live = BlockingRegistry(Store(db), Limits(snapshot_every=37))
        script(live, range(len(got) // len(STUDENTS), cut), got)
        if cut != 40:
            live.close()
    assert got == expected
    assert_same_curricula(live, reference)
    live.close()
    reference.close()


def test_snapshots_follow_refits_and_replay_is_a_short_tail(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    registry = BlockingRegistry(Store(str(db)), Limits(snapshot_every=10_000))
    registry.create_classroom(SPEC)
    registry.add_student("room", "alp", TeacherSpec("alp-gmm", 1, FAST_ALP_GMM))
    task = registry.sample_task("room", "alp")
    for _ in range(50):  # fits at 20 and 40 episodes
        ack = registry.report_episode(
            "room", "alp", task.task_id, reward_of(task.values), None, True
        )
        assert ack.next is not None
        task = ack.next
    registry.close()
    with sqlite3.connect(db) as conn:
        (snapshot_seq,) = conn.execute("SELECT seq FROM snapshots").fetchone()
        (last_seq,) = conn.execute("SELECT MAX(seq) FROM events").fetchone()
    # Snapshot right after the 40th report (+ its issue): replay covers 10 episodes only.
    assert snapshot_seq == 2 * 40 + 1
    assert last_seq - snapshot_seq == 2 * 10
    restarted = BlockingRegistry(Store(str(db)))
    assert restarted.curriculum("room", "alp").state.fit_count == 2
    restarted.close()


def test_replay_that_diverges_from_the_log_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    registry = BlockingRegistry(Store(str(db)))
    registry.create_classroom(SPEC)
    registry.add_student("room", "r", TeacherSpec("random", 1))
    for _ in range(3):
        registry.sample_task("room", "r")
    registry.close()
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE events SET task = ? WHERE seq = 2", (np.zeros(2).tobytes(),))
    with pytest.raises(StoreError, match="diverged"):
        BlockingRegistry(Store(str(db)))


def test_duplicate_reports_are_acknowledged_and_applied_once() -> None:
    registry = BlockingRegistry(Store(":memory:"))
    registry.create_classroom(SPEC)
    registry.add_student("room", "r", TeacherSpec("random", 1))
    task = registry.sample_task("room", "r")
    first = registry.report_episode("room", "r", task.task_id, 0.5, None, True)
    again = registry.report_episode("room", "r", task.task_id, 0.9, None, True)
    assert not first.duplicate and again.duplicate
    assert first.episodes == again.episodes == 1
    assert first.next is not None and again.next is not None
    assert again.next.task_id == first.next.task_id  # the same answer, no new task
    assert registry.get_student("room", "r").tasks_issued == 2
    with pytest.raises(NotFoundError, match="never issued"):
        registry.report_episode("room", "r", "t1.99", 0.5)
    registry.close()


def test_group_commit_serves_many_threads_and_a_bad_write_fails_alone(tmp_path: Path) -> None:
    store = Store(str(tmp_path / "s.db"))
    store.write([Store.op_put_classroom("a", {"x": 1})])

    def writer(i: int) -> None:
        for j in range(50):
            store.write([Store.op_issue(i, j + 1, j, np.array([0.5, 1.0]))])

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
    bad = store.submit([Store.op_put_classroom("a", {"x": 2})])  # duplicate key
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with pytest.raises(StoreError, match="UNIQUE"):
        bad.result(5)
    store.close()
    with sqlite3.connect(tmp_path / "s.db") as conn:
        assert conn.execute("SELECT COUNT(*) FROM events").fetchone() == (400,)
        assert conn.execute("SELECT spec FROM classrooms").fetchall() == [('{"x": 1}',)]


def test_delete_removes_everything_and_ids_stay_unique(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    registry = BlockingRegistry(Store(str(db)))
    registry.create_classroom(SPEC)
    registry.add_student("room", "r", TeacherSpec("random", 1))
    old = registry.sample_task("room", "r")
    with pytest.raises(AlreadyExistsError):
        registry.create_classroom(SPEC)
    registry.delete_classroom("room")
    registry.create_classroom(SPEC)
    registry.add_student("room", "r", TeacherSpec("random", 1))
    new = registry.sample_task("room", "r")
    assert new.task_id != old.task_id  # a stale retry cannot hit the new student
    with pytest.raises(NotFoundError):
        registry.report_episode("room", "r", old.task_id, 0.1)
    registry.close()
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT COUNT(*) FROM events").fetchone() == (1,)
        assert conn.execute("SELECT COUNT(*) FROM students").fetchone() == (1,)


def test_snapshots_count_every_event_live_as_on_replay(tmp_path: Path) -> None:
    """``snapshot_every`` counts events, whichever call made them: the issues of
    SampleTask as well as reports (a restarted student, which counts the events it
    replays, then snapshots exactly where a never-stopped one does)."""
    db = tmp_path / "service.db"
    registry = BlockingRegistry(Store(str(db)), Limits(snapshot_every=10))
    registry.create_classroom(SPEC)
    registry.add_student("room", "r", TeacherSpec("random", 1))  # never refits
    for i in range(12):  # issue, report: 2 events per round, 24 in all
        task = registry.sample_task("room", "r")
        registry.report_episode("room", "r", task.task_id, 0.5)
        if i == 6:  # a restart after 14 events, 4 of them after the snapshot at 10
            registry.close()
            registry = BlockingRegistry(Store(str(db)), Limits(snapshot_every=10))
    registry.close()
    with sqlite3.connect(db) as conn:
        (snapshot_seq,) = conn.execute("SELECT seq FROM snapshots").fetchone()
    assert snapshot_seq == 20


def test_a_retried_sample_task_gets_the_same_task_even_after_a_restart(tmp_path: Path) -> None:
    db = str(tmp_path / "teacher.db")
    registry = BlockingRegistry(Store(db))
    registry.create_classroom(SPEC)
    registry.add_student("room", "s", TeacherSpec("random", 7))
    first = registry.sample_task("room", "s", request_id="req-1")
    retry = registry.sample_task("room", "s", request_id="req-1")
    other = registry.sample_task("room", "s", request_id="req-2")
    plain = registry.sample_task("room", "s")  # no request id: always a new task
    assert retry.task_id == first.task_id and np.array_equal(retry.values, first.values)
    assert len({first.task_id, other.task_id, plain.task_id}) == 3
    assert registry.get_student("room", "s").outstanding_tasks == 3
    registry.report_episode("room", "s", first.task_id, 1.0)
    registry.close()

    reloaded = BlockingRegistry(Store(db))
    late = reloaded.sample_task("room", "s", request_id="req-1")  # answered before the stop
    assert late.task_id == first.task_id and np.array_equal(late.values, first.values)
    assert reloaded.get_student("room", "s").outstanding_tasks == 2  # nothing new was issued
    with pytest.raises(ValueError, match="request id"):
        reloaded.sample_task("room", "s", request_id="bad id with spaces")
    reloaded.close()


def test_a_schema_1_database_is_migrated_and_continues_exactly(tmp_path: Path) -> None:
    """A file of the first release: no request ids, teachers without gmm_backend (they
    fitted with scikit-learn). After the migration they go on exactly, still on sklearn."""
    from teacher_service.teachers import decode_state, encode_state

    db = str(tmp_path / "old.db")
    registry = BlockingRegistry(Store(db))
    registry.create_classroom(SPEC)
    legacy = {**FAST_ALP_GMM, "gmm_backend": "sklearn"}
    registry.add_student("room", "s", TeacherSpec("alp-gmm", 1, legacy))
    registry.add_student("room", "r", TeacherSpec("random", 2))
    task = registry.sample_task("room", "s")
    for _ in range(50):  # two refits, so the snapshot holds sklearn fits
        ack = registry.report_episode("room", "s", task.task_id, reward_of(task.values), None, True)
        assert ack.next is not None
        task = ack.next
    registry.close()
    expected = _continue(db, task)
    # Rewrite the file as the first release wrote it.
    with sqlite3.connect(db) as conn:
        conn.execute("ALTER TABLE events DROP COLUMN request_id")
        conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
        for key, spec_json in conn.execute("SELECT student_key, spec FROM students").fetchall():
            spec = json.loads(spec_json)
            spec["hyperparameters"].pop("gmm_backend", None)
            conn.execute(
                "UPDATE students SET spec = ? WHERE student_key = ?", (json.dumps(spec), key)
            )
        for key, blob in conn.execute("SELECT student_key, state FROM snapshots").fetchall():
            state = decode_state(blob)
            state["teacher"]["hyperparameters"].pop("gmm_backend", None)
            conn.execute(
                "UPDATE snapshots SET state = ? WHERE student_key = ?", (encode_state(state), key)
            )
    assert _continue(db, task) == expected
    migrated = BlockingRegistry(Store(db))
    assert migrated.get_student("room", "s").teacher.hyperparameters["gmm_backend"] == "sklearn"
    assert "gmm_backend" not in migrated.get_student("room", "r").teacher.hyperparameters
    migrated.close()
    with sqlite3.connect(db) as conn:
        version = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
    assert version == (str(SCHEMA_VERSION),)


def _continue(db: str, task: Any) -> list[list[float]]:
    """Copy ``db``, reopen the copy, run 30 more episodes; the tasks it was given."""
    import shutil

    copy = db + ".copy"
    for suffix in ("", "-wal", "-shm"):
        if Path(db + suffix).exists():
            shutil.copy(db + suffix, copy + suffix)
    registry = BlockingRegistry(Store(copy))
    seen = []
    for _ in range(30):
        ack = registry.report_episode("room", "s", task.task_id, reward_of(task.values), None, True)
        assert ack.next is not None
        task = ack.next
        seen.append(task.values.tolist())
    registry.close()
    for suffix in ("", "-wal", "-shm"):
        Path(copy + suffix).unlink(missing_ok=True)
    return seen


def test_a_lazy_registry_loads_students_on_first_use_and_continues_exactly(
    tmp_path: Path, prior: dict
) -> None:
    db = str(tmp_path / "service.db")
    registry = BlockingRegistry(Store(db))
    populate(registry, prior)
    script(registry, range(6), [])
    registry.close()
    eager = BlockingRegistry(Store(db))
    expected: list[Any] = []
    script(eager, range(6, 9), expected)
    eager.close()

    registry = BlockingRegistry(Store(db + ".lazy"))  # the same history again, reopened lazily
    populate(registry, prior)
    script(registry, range(6), [])
    registry.close()
    lazy = BlockingRegistry(Store(db + ".lazy"), lazy=True)
    status = lazy.load_status()
    assert status.unloaded and not status.loaded  # nothing loaded yet
    with pytest.raises(AlreadyExistsError):
        lazy.add_student("room", "alp", TeacherSpec("random", 9))  # stored, not loaded
    got: list[Any] = []
    script(lazy, range(6, 9), got)  # each student loads on its first request
    assert got == expected
    assert lazy.preload() == 0  # all were loaded by their requests
    lazy.close()


def test_a_lazy_registry_lists_deletes_and_isolates_a_broken_student(tmp_path: Path) -> None:
    db = str(tmp_path / "service.db")
    registry = BlockingRegistry(Store(db))
    registry.create_classroom(SPEC)
    for i, sid in enumerate(("a", "b", "c")):
        registry.add_student("room", sid, TeacherSpec("random", i))
        registry.sample_task("room", sid)
        registry.sample_task("room", sid)
    registry.close()
    with sqlite3.connect(db) as conn:  # corrupt b's log
        key = conn.execute("SELECT student_key FROM students WHERE student_id='b'").fetchone()
        conn.execute(
            "UPDATE events SET task = ? WHERE student_key = ? AND seq = 2",
            (np.zeros(2).tobytes(), key[0]),
        )
    lazy = BlockingRegistry(Store(db), lazy=True)
    assert lazy.preload(stop_on_error=False) == 2  # a and c; b is logged and skipped
    assert lazy.get_student("room", "c").tasks_issued == 2
    with pytest.raises(StoreError, match="diverged"):
        lazy.sample_task("room", "b")
    lazy.close()

    lazy = BlockingRegistry(Store(db), lazy=True)
    assert lazy.get_student("room", "a").tasks_issued == 2
    lazy.delete_classroom("room")  # b and c were never loaded
    with pytest.raises(NotFoundError):
        lazy.get_student("room", "c")
    lazy.create_classroom(SPEC)
    fresh = lazy.add_student("room", "c", TeacherSpec("random", 5))
    assert fresh.tasks_issued == 0
    lazy.close()


def _rows(db: str) -> list[Any]:
    with sqlite3.connect(db) as conn:
        return [
            conn.execute(f"SELECT * FROM {table} ORDER BY 1, 2").fetchall()
            for table in ("classrooms", "students", "events", "snapshots")
        ]


def test_a_damaged_student_is_unavailable_alone_and_its_rows_are_kept(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    db = str(tmp_path / "service.db")
    registry = BlockingRegistry(Store(db), limits=Limits(snapshot_every=2))
    registry.create_classroom(SPEC)
    for i, sid in enumerate(("spec", "prior", "snapshot", "fine")):
        registry.add_student("room", sid, TeacherSpec("random", i))
        task = registry.sample_task("room", sid)
        for _ in range(3):
            ack = registry.report_episode("room", sid, task.task_id, 0.5, None, True)
            assert ack.next is not None
            task = ack.next
    registry.close()
    with sqlite3.connect(db) as conn:
        keys = dict(conn.execute("SELECT student_id, student_key FROM students"))
        conn.execute("UPDATE students SET spec = '[1]' WHERE student_key = ?", (keys["spec"],))
        conn.execute("UPDATE students SET prior = '{' WHERE student_key = ?", (keys["prior"],))
        conn.execute(
            "UPDATE snapshots SET state = x'00' WHERE student_key = ?", (keys["snapshot"],)
        )
    before = _rows(db)

    lazy = BlockingRegistry(Store(db), lazy=True)
    with caplog.at_level("ERROR", logger="teacher_service"):
        assert lazy.preload(stop_on_error=False) == 1
        (room,) = lazy.list_classrooms()
        assert [s.student_id for s in room.students] == ["spec", "prior", "snapshot", "fine"]
        info = {s.student_id: s for s in room.students}
        assert info["fine"].unavailable == "" and info["fine"].tasks_issued == 4
        assert "spec is unreadable" in info["spec"].unavailable
        assert "prior is unreadable" in info["prior"].unavailable
        assert "snapshot at event" in info["snapshot"].unavailable
        assert info["snapshot"].teacher.algorithm == "random"  # what is readable is shown
        for sid in ("spec", "prior", "snapshot"):
            for call in (lazy.sample_task, lazy.curriculum, lazy.export_prior):
                with pytest.raises(DataLossError) as refused:
                    call("room", sid)
                assert str(refused.value) == info[sid].unavailable
            assert lazy.get_student("room", sid) == info[sid]  # listed, not refused
        with pytest.raises(AlreadyExistsError):
            lazy.add_student("room", "spec", TeacherSpec("random", 9))
        lazy.sample_task("room", "fine")
    # One line per damaged student, however often it was asked for, and no traceback.
    assert len(caplog.records) == 3
    assert all(record.exc_info is None for record in caplog.records)
    lazy.close()
    after = _rows(db)
    assert after[:2] == before[:2] and after[3] == before[3]  # nothing stored changed...
    assert set(before[2]) <= set(after[2])  # ...or was lost (fine's one new issue added)

    with pytest.raises(DataLossError, match="spec is unreadable"):
        BlockingRegistry(Store(db))  # an eager registry refuses to start
    lazy = BlockingRegistry(Store(db), lazy=True)
    lazy.delete_classroom("room")  # deleting the classroom still works
    lazy.close()
    assert _rows(db) == [[], [], [], []]


def test_a_schema_2_database_pins_the_earlier_teacher_defaults(tmp_path: Path) -> None:
    """Students of a release before the reference check (schema 2) ran the Oracle with a
    unit-box std, 51 positions and ">", IN-R with a window of 50 and ">=", AGAIN-R without
    its stop rule. After the migration they continue exactly as that release would."""
    from teacher_service.teachers import decode_state, encode_state
    from teacher_service.teachers.factory import BEFORE_REFERENCE_CHECK
    from tests.teacher_service.conftest import handmade_prior

    prior = handmade_prior([0.5, 0.5])
    students = {
        "oracle": ("oracle", {"window": 5, "reward_threshold": 0.4}, None),
        "inr": ("in-r", {"update_rate": 10}, prior),
        "againr": ("again-r", dict(FAST_ALP_GMM), prior),
        "againt": ("again-t", {"update_rate": 15, **FAST_ALP_GMM}, prior),
    }
    db = str(tmp_path / "old.db")
    registry = BlockingRegistry(Store(db), Limits(snapshot_every=25))
    registry.create_classroom(SPEC)
    for sid, (algorithm, hyper, with_prior) in students.items():
        pinned = {**hyper, **BEFORE_REFERENCE_CHECK[algorithm]}
        registry.add_student("room", sid, TeacherSpec(algorithm, 3, pinned), prior=with_prior)
    tasks = {sid: registry.sample_task("room", sid) for sid in students}
    for _ in range(300):  # past where a stop rule would have ended AGAIN-R's curriculum
        for sid in students:
            reward = 0.5 if sid == "inr" else reward_of(tasks[sid].values)  # IN-R: ties
            ack = registry.report_episode("room", sid, tasks[sid].task_id, reward, None, True)
            assert ack.next is not None
            tasks[sid] = ack.next
    registry.close()
    expected = _continue_all(db, tasks)
    # Rewrite the file as the earlier release wrote it: no pins, no new state keys.
    new_hyper = ("variance", "advance_on_tie", "stop_at_end", "stop_after", "rho_after_stop")
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
        for key, spec_json in conn.execute("SELECT student_key, spec FROM students").fetchall():
            spec = json.loads(spec_json)
            spec["hyperparameters"] = students[_sid_of(conn, key)][1]
            conn.execute(
                "UPDATE students SET spec = ? WHERE student_key = ?", (json.dumps(spec), key)
            )
        for key, blob in conn.execute("SELECT student_key, state FROM snapshots").fetchall():
            state = decode_state(blob)
            for name in new_hyper:
                state["teacher"]["hyperparameters"].pop(name, None)
            state["teacher"]["teacher"].pop("episodes_at_end", None)
            state["teacher"]["teacher"].pop("in_stopped", None)
            conn.execute(
                "UPDATE snapshots SET state = ? WHERE student_key = ?", (encode_state(state), key)
            )
    assert _continue_all(db, tasks) == expected
    migrated = BlockingRegistry(Store(db))
    for sid, (algorithm, _, _) in students.items():
        shown = migrated.get_student("room", sid).teacher.hyperparameters
        for name, value in BEFORE_REFERENCE_CHECK[algorithm].items():
            assert shown[name] == value
    view = migrated.curriculum("room", "againr")
    assert "in" in {g.source for g in view.state.gaussians}  # never stopped
    assert migrated.curriculum("room", "oracle").state.in_length == 51
    migrated.close()
    with sqlite3.connect(db) as conn:
        version = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        assert conn.execute("SELECT COUNT(*) FROM snapshots").fetchone()[0] == len(students)
    assert version == (str(SCHEMA_VERSION),)


def _sid_of(conn: sqlite3.Connection, key: int) -> str:
    row = conn.execute("SELECT student_id FROM students WHERE student_key = ?", (key,))
    return str(row.fetchone()[0])


def _continue_all(db: str, tasks: dict[str, Any]) -> dict[str, list[list[float]]]:
    """Copy ``db``, reopen the copy, run 60 more episodes per student; their tasks."""
    import shutil

    copy = db + ".copy"
    for suffix in ("", "-wal", "-shm"):
        if Path(db + suffix).exists():
            shutil.copy(db + suffix, copy + suffix)
    registry = BlockingRegistry(Store(copy))
    seen: dict[str, list[list[float]]] = {sid: [] for sid in tasks}
    current = dict(tasks)
    for _ in range(60):
        for sid in tasks:
            reward = 0.5 if sid == "inr" else reward_of(current[sid].values)
            ack = registry.report_episode("room", sid, current[sid].task_id, reward, None, True)
            assert ack.next is not None
            current[sid] = ack.next
            seen[sid].append(current[sid].values.tolist())
    registry.close()
    for suffix in ("", "-wal", "-shm"):
        Path(copy + suffix).unlink(missing_ok=True)
    return seen


def test_a_schema_3_database_gains_the_pool_and_its_students_continue(tmp_path: Path) -> None:
    """3 -> 4 adds the pool table (classroom teaching), 4 -> 5 the pool versions; nothing
    stored before changes."""
    db = str(tmp_path / "v3.db")
    registry = BlockingRegistry(Store(db))
    registry.create_classroom(SPEC)
    registry.add_student("room", "s", TeacherSpec("alp-gmm", 3, {"fit_rate": 20}))
    task = registry.sample_task("room", "s")
    for _ in range(30):
        ack = registry.report_episode("room", "s", task.task_id, reward_of(task.values), None, True)
        assert ack.next is not None
        task = ack.next
    registry.close()
    with sqlite3.connect(db) as conn:  # as the earlier release left it
        conn.execute("DROP TABLE pool")
        conn.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
    migrated = BlockingRegistry(Store(db))
    assert migrated.get_student("room", "s").episodes == 30
    assert migrated.report_episode("room", "s", task.task_id, 0.5, None, True).episodes == 31
    migrated.close()
    with sqlite3.connect(db) as conn:
        version = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        assert conn.execute("SELECT COUNT(*) FROM pool").fetchone()[0] == 0
    assert version == (str(SCHEMA_VERSION),)


def test_a_newer_database_is_refused_by_name(tmp_path: Path) -> None:
    db = str(tmp_path / "newer.db")
    Store(db).close()
    newer = SCHEMA_VERSION + 1
    with sqlite3.connect(db) as conn:
        conn.execute(f"UPDATE meta SET value = '{newer}' WHERE key = 'schema_version'")
    with pytest.raises(
        StoreError, match=f"has schema version {newer}, this server reads version {SCHEMA_VERSION}"
    ):
        Store(db)


def test_a_negative_zero_reward_restores_as_it_was_served(tmp_path: Path) -> None:
    """SQLite stores a REAL -0.0 as 0: the registry takes every reward as +0.0 at once, so
    a restarted student's recent rewards (and teacher) equal the live one's bit for bit."""
    db = str(tmp_path / "t.db")
    registry = BlockingRegistry(Store(db))
    registry.create_classroom(SPEC)
    registry.add_student("room", "rand", TeacherSpec("random", 2))
    for _ in range(3):
        task = registry.sample_task("room", "rand")
        registry.report_episode("room", "rand", task.task_id, -0.0)
    live = registry.curriculum("room", "rand", recent_limit=10).recent_rewards
    registry.close()
    restarted = BlockingRegistry(Store(db))
    replayed = restarted.curriculum("room", "rand", recent_limit=10).recent_rewards
    restarted.close()
    assert live.tobytes() == replayed.tobytes()
    assert not np.signbit(live).any()


def test_a_schema_5_database_gains_the_success_column_and_continues(tmp_path: Path) -> None:
    """5 -> 6 adds ``report_data.success``: a student stored before it continues, and the
    successes reported from then on are logged and replayed."""
    db = str(tmp_path / "v5.db")
    hyper = {"success_threshold": 0.5, "ss_update_frequency": 5, "setter_hidden_size": 8}
    registry = BlockingRegistry(Store(db))
    registry.create_classroom(SPEC)
    registry.add_student("room", "s", TeacherSpec("setter-solver", 3, hyper))
    for _ in range(12):
        task = registry.sample_task("room", "s")
        registry.report_episode("room", "s", task.task_id, reward_of(task.values))
    registry.close()
    with sqlite3.connect(db) as conn:  # as the earlier release left it
        conn.execute("ALTER TABLE report_data DROP COLUMN success")
        conn.execute("UPDATE meta SET value = '5' WHERE key = 'schema_version'")
    migrated = BlockingRegistry(Store(db))
    for n in range(12):
        task = migrated.sample_task("room", "s")
        said = EpisodeData(success=n % 2 == 0)
        migrated.report_episode("room", "s", task.task_id, 0.0, episode=said)
    live = migrated.curriculum("room", "s")
    migrated.close()
    with sqlite3.connect(db) as conn:
        version = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        logged = [row[0] for row in conn.execute("SELECT success FROM report_data ORDER BY seq")]
    assert version == (str(SCHEMA_VERSION),)
    assert logged == [1, 0] * 6
    restarted = BlockingRegistry(Store(db))
    assert same_state(restarted.curriculum("room", "s").state, live.state)
    assert restarted.get_student("room", "s").episodes == 24
    restarted.close()


def _as_two_rows(conn: sqlite3.Connection) -> int:
    """Rewrite every report-and-issue row as the report row and the issue row that a
    schema-6 server wrote for it; how many it rewrote."""
    rows = conn.execute(
        "SELECT student_key, seq, task_n, task, reward, next_n FROM events WHERE kind = ?",
        (REPORT_ISSUE,),
    ).fetchall()
    for key, seq, task_n, blob, reward, next_n in rows:
        half = len(blob) // 2
        conn.execute("DELETE FROM events WHERE student_key = ? AND seq = ?", (key, seq))
        conn.execute(
            "INSERT INTO events VALUES (?, ?, ?, ?, ?, ?, ?, NULL)",
            (key, seq - 1, REPORT, task_n, blob[:half], reward, next_n),
        )
        conn.execute(
            "INSERT INTO events VALUES (?, ?, ?, ?, ?, NULL, NULL, NULL)",
            (key, seq, ISSUE, next_n, blob[half:]),
        )
    return len(rows)


def test_a_report_and_its_next_task_are_one_event_row(tmp_path: Path) -> None:
    """Schema 7: a report answered with the next task writes one row, not two; one that
    is not (or whose issue expires tasks or carries a request id) keeps its own rows."""
    db = str(tmp_path / "rows.db")
    registry = BlockingRegistry(Store(db), Limits(snapshot_every=10_000))
    registry.create_classroom(SPEC)
    registry.add_student("room", "s", TeacherSpec("alp-gmm", 1, FAST_ALP_GMM))
    task = registry.sample_task("room", "s", request_id="r1")
    for _ in range(50):
        ack = registry.report_episode("room", "s", task.task_id, reward_of(task.values), None, True)
        assert ack.next is not None
        task = ack.next
    registry.report_episode("room", "s", task.task_id, 0.5)  # no next task: a report row
    registry.close()
    with sqlite3.connect(db) as conn:
        kinds = [k for (k,) in conn.execute("SELECT kind FROM events ORDER BY seq")]
        (last_seq,) = conn.execute("SELECT MAX(seq) FROM events").fetchone()
    assert kinds == [ISSUE] + [REPORT_ISSUE] * 50 + [REPORT]
    assert last_seq == 1 + 2 * 50 + 1  # each row still counts the events it stands for


def test_a_schema_6_database_with_two_rows_per_report_continues_exactly(
    tmp_path: Path, prior: dict
) -> None:
    """6 -> 7: a store whose reports and next tasks are separate rows (every store before
    schema 7) is read as it is, continues exactly as if never stopped, and writes one row
    per report from then on."""
    db = str(tmp_path / "v6.db")
    reference = BlockingRegistry(Store(":memory:"))
    populate(reference, prior)
    expected: list[Any] = []
    script(reference, range(30), expected)

    live = BlockingRegistry(Store(db), Limits(snapshot_every=1_000))
    populate(live, prior)
    got: list[Any] = []
    script(live, range(14), got)
    live.close()
    with sqlite3.connect(db) as conn:  # as a schema-6 server left it
        assert _as_two_rows(conn) == 14 * len(STUDENTS)
        conn.execute("UPDATE meta SET value = '6' WHERE key = 'schema_version'")
    migrated = BlockingRegistry(Store(db), Limits(snapshot_every=1_000))
    script(migrated, range(14, 30), got)
    migrated.close()
    assert got == expected
    with sqlite3.connect(db) as conn:
        version = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        merged = conn.execute("SELECT COUNT(*) FROM events WHERE kind = ?", (REPORT_ISSUE,))
        assert merged.fetchone() == (16 * len(STUDENTS),)
    assert version == (str(SCHEMA_VERSION),)
    restarted = BlockingRegistry(Store(db))
    assert_same_curricula(restarted, reference)
    restarted.close()
    reference.close()


def test_a_step_that_fails_after_a_report_applied_still_logs_the_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Memory is never ahead of the log: when the next task's draw fails after the report
    was applied, the report is logged (naming no next task) before the error comes back,
    and a restart continues from it."""
    from teacher_service.registry.student import Student

    db = str(tmp_path / "fails.db")
    registry = BlockingRegistry(Store(db))
    registry.create_classroom(SPEC)
    registry.add_student("room", "s", TeacherSpec("random", 1))
    task = registry.sample_task("room", "s")
    issue = Student.issue

    def broken(self: Student, request_id: str = "") -> Any:
        raise RuntimeError("the draw failed")

    monkeypatch.setattr(Student, "issue", broken)
    with pytest.raises(RuntimeError, match="the draw failed"):
        registry.report_episode("room", "s", task.task_id, 0.5, None, True)
    monkeypatch.setattr(Student, "issue", issue)
    after = registry.sample_task("room", "s")
    registry.close()
    restarted = BlockingRegistry(Store(db))
    assert restarted.get_student("room", "s").episodes == 1
    retry = restarted.report_episode("room", "s", task.task_id, 0.5, None, True)
    assert retry.duplicate and retry.next is None  # no task was issued with it
    restarted.report_episode("room", "s", after.task_id, 0.25)
    assert restarted.get_student("room", "s").episodes == 2
    restarted.close()
