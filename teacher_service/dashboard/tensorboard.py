"""Curricula to TensorBoard from the teacher's side (``classroom serve --tensorboard DIR``).

Every student gets an event file under ``DIR/<classroom>/<student>/``, written at each
change of its curriculum (a refit, an IN advance, the pool choice; the WatchCurriculum
machinery, :meth:`Registry.watch`) and once when it is first seen, with the step = its
episode count:

- scalars ``curriculum/fit_count``, ``random_ratio``, ``gaussians``, ``alp_mean``,
  ``alp_max``, ``version``, ``in_index`` (IN/AGAIN) and ``extra/<name>`` (the teacher's
  own numbers, e.g. IN-R's window mean and threshold);
- the image ``curriculum/task_density``: the density tasks are drawn from over the first
  two dimensions (uniform with the random ratio, else a Gaussian picked by ALP, as the
  teachers sample), on a 96 x 96 grid, with the Viridis colours.

Point a trainer's TensorBoard (or W&B's TensorBoard sync) at a folder that holds both its
own run and ``DIR``, and the curriculum shows beside its losses. New students are picked
up within :data:`SCAN_EVERY_S`; the files are written on a thread of their own, never on
the service's loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from teacher_service.errors import DataLossError, NotFoundError
from teacher_service.models import ClassroomSpec, CurriculumView
from teacher_service.teachers import CurriculumState

__all__ = ["GRID", "SCAN_EVERY_S", "TensorBoardWriter", "curriculum_scalars", "density_image"]

log = logging.getLogger("teacher_service.dashboard")

SCAN_EVERY_S = 2.0
GRID = 96


def curriculum_scalars(state: CurriculumState, version: int) -> dict[str, float]:
    alps = [g.alp for g in state.gaussians if math.isfinite(g.alp)]
    scalars = {
        "curriculum/fit_count": float(state.fit_count),
        "curriculum/random_ratio": float(state.random_ratio),
        "curriculum/gaussians": float(len(state.gaussians)),
        "curriculum/alp_mean": float(np.mean(alps)) if alps else 0.0,
        "curriculum/alp_max": float(max(alps)) if alps else 0.0,
        "curriculum/version": float(version),
    }
    if state.in_index is not None:
        scalars["curriculum/in_index"] = float(state.in_index)
    for name, value in state.extra.items():
        if math.isfinite(value):
            scalars[f"curriculum/extra/{name}"] = float(value)
    return scalars


def density_image(state: CurriculumState, spec: ClassroomSpec, grid: int = GRID) -> np.ndarray:
    """The sampling density over dimensions 0 and 1 as an RGB image (grid, grid, 3),
    uint8, low values of dimension 1 at the bottom."""
    from matplotlib import colormaps

    dims = (0, min(1, spec.dim - 1))
    lo = np.array([spec.low[d] for d in dims])
    hi = np.array([spec.high[d] for d in dims])
    xs = np.linspace(lo[0], hi[0], grid)
    ys = np.linspace(lo[1], hi[1], grid)
    points = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    area = float(np.prod(np.where(hi > lo, hi - lo, 1.0)))
    density = np.full(len(points), state.random_ratio / area)
    gaussians = state.gaussians
    if gaussians:
        alps = np.array([max(g.alp, 0.0) for g in gaussians])
        picks = alps / alps.sum() if alps.sum() > 0 else np.full(len(gaussians), 1 / len(gaussians))
        for pick, g in zip(picks, gaussians, strict=True):
            mean = np.array([g.mean[d] for d in dims])
            cov = np.array([[g.covariance[a][b] for b in dims] for a in dims])
            cov = cov + 1e-9 * np.eye(2)
            inverse = np.linalg.inv(cov)
            offset = points - mean
            exponent = -0.5 * np.einsum("ni,ij,nj->n", offset, inverse, offset)
            norm = 2 * math.pi * math.sqrt(max(np.linalg.det(cov), 1e-300))
            density += (1 - state.random_ratio) * pick * np.exp(exponent) / norm
    image = density.reshape(grid, grid)[::-1]  # row 0 at the top: high y
    scaled = image / image.max() if image.max() > 0 else image
    rgb = colormaps["viridis"](scaled)[..., :3]
    return (255 * rgb).astype(np.uint8)


class _Student:
    def __init__(self, folder: Path) -> None:
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(folder), flush_secs=5)

    def write(self, view: CurriculumView, spec: ClassroomSpec) -> None:
        step = view.state.episodes
        for tag, value in curriculum_scalars(view.state, view.version).items():
            self.writer.add_scalar(tag, value, step)
        image = density_image(view.state, spec)
        self.writer.add_image("curriculum/task_density", image, step, dataformats="HWC")
        self.writer.flush()


class TensorBoardWriter:
    """Follows every student of ``registry`` and writes its curricula under ``folder``."""

    def __init__(self, registry: Any, folder: str | Path) -> None:
        self.registry = registry
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._files = ThreadPoolExecutor(1, thread_name_prefix="tensorboard")
        self._students: dict[tuple[str, str], _Student] = {}
        self._follows: dict[tuple[str, str], asyncio.Task[None]] = {}
        self._skip: set[tuple[str, str]] = set()
        self._scan: asyncio.Task[None] | None = None
        self.written = 0
        """Curricula written so far (tests wait for it)."""

    async def start(self) -> None:
        self._scan = asyncio.create_task(self._scan_forever())

    async def _scan_forever(self) -> None:
        while True:
            try:
                await self.scan()
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("tensorboard: scanning the students failed")
            await asyncio.sleep(SCAN_EVERY_S)

    async def scan(self) -> None:
        """Follow the students not followed yet."""
        for room in await self.registry.list_classrooms():
            for info in room.students:
                key = (room.classroom_id, info.student_id)
                if key in self._follows or key in self._skip or info.unavailable:
                    continue
                try:
                    watch = await self.registry.watch(*key, 0)
                except (NotFoundError, DataLossError):
                    self._skip.add(key)
                    continue
                self._follows[key] = asyncio.create_task(self._follow(key, watch, room.spec))

    async def _follow(self, key: tuple[str, str], watch: Any, spec: ClassroomSpec) -> None:
        loop = asyncio.get_running_loop()
        view: CurriculumView | None = watch.view
        try:
            while view is not None:
                await loop.run_in_executor(self._files, self._write, key, view, spec)
                view = await watch.changes.get()
        finally:
            watch.cancel()
            self._follows.pop(key, None)

    def _write(self, key: tuple[str, str], view: CurriculumView, spec: ClassroomSpec) -> None:
        student = self._students.get(key)
        if student is None:
            student = self._students[key] = _Student(self.folder / key[0] / key[1])
        try:
            student.write(view, spec)
            self.written += 1
        except Exception:
            log.exception("tensorboard: writing %s/%s failed", *key)

    async def close(self) -> None:
        if self._scan is not None:
            self._scan.cancel()
        for task in list(self._follows.values()):
            task.cancel()
        for task in list(self._follows.values()):
            with contextlib.suppress(asyncio.CancelledError):
                await task
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._files, self._close_files)
        self._files.shutdown(wait=True)

    def _close_files(self) -> None:
        for student in self._students.values():
            student.writer.close()
