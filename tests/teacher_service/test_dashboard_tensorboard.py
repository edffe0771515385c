"""``--tensorboard DIR``: each student's curriculum scalars and task-density image at
every refit, written from the teacher's side and read back with TensorBoard's reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from teacher_service.client import TeacherClient
from teacher_service.dashboard.tensorboard import GRID, density_image
from teacher_service.models import ClassroomSpec
from teacher_service.server import create_server
from teacher_service.teachers import CurriculumState, GaussianView
from tests.teacher_service.dashboard_support import (
    HIGH,
    LOW,
    NAMES,
    REWARDS,
    drive,
    toy,
    wait_until,
)


def test_refits_are_written_for_tensorboard(tmp_path: Path) -> None:
    server, port = create_server("127.0.0.1:0", tensorboard=str(tmp_path / "tb"))
    server.start()
    try:
        with TeacherClient(f"127.0.0.1:{port}", timeout=30) as client:
            client.create_classroom("room", LOW, HIGH, NAMES, REWARDS)
            client.add_student("room", "alp", "alp-gmm", seed=1, hyperparameters={"fit_rate": 50})
            wait_until(lambda: server.tensorboard.written >= 1, what="the first curriculum")
            drive(client, "room", "alp", toy(), 120)  # refits at 50 and 100
            wait_until(lambda: server.tensorboard.written >= 3, what="two refits")
    finally:
        server.stop()
    folder = tmp_path / "tb" / "room" / "alp"
    events = EventAccumulator(str(folder), size_guidance={"images": 0, "scalars": 0})
    events.Reload()
    fits = events.Scalars("curriculum/fit_count")
    assert [(e.step, e.value) for e in fits] == [(0, 0.0), (50, 1.0), (100, 2.0)]
    assert events.Scalars("curriculum/random_ratio")[0].value == 1.0
    assert events.Scalars("curriculum/gaussians")[-1].value >= 2
    images = events.Images("curriculum/task_density")
    assert [i.step for i in images] == [0, 50, 100]
    assert (images[-1].width, images[-1].height) == (GRID, GRID)


def test_density_image_is_bright_where_the_teacher_samples() -> None:
    spec = ClassroomSpec("room", tuple(NAMES), tuple(LOW), tuple(HIGH), REWARDS)
    g = GaussianView(1.0, (0.5, 5.0), ((0.01, 0.0), (0.0, 0.01)), 0.5, "alp-gmm")
    image = density_image(CurriculumState("alp-gmm", 10, 1, 0.1, (g,)), spec)
    assert image.shape == (GRID, GRID, 3) and image.dtype == np.uint8
    brightness = image.sum(axis=2)
    row, column = np.unravel_index(np.argmax(brightness), brightness.shape)
    # x = 0.5 of [0, 3] is column 16 of 96; y = 5 of [0, 6] is near the top (row 15).
    assert abs(column - 15.5) <= 2 and abs(row - 15.5) <= 2
    uniform = density_image(CurriculumState("random", 0, 0, 1.0), spec)
    assert len(np.unique(uniform.reshape(-1, 3), axis=0)) == 1
