"""This machine's SAC walker training speed, measured in a few seconds and cached per machine.

``classroom run`` prints an experiment's cost in CPU-hours. A constant measured on one CPU
(``orchestration.cli_run.OUR_STEPS_PER_CPU_S``) misleads on another: the same fp32 SAC
update at the paper's settings took 57 ms on the AMD EPYC with AVX512-BF16 where that
constant was measured and 85 ms on the shared AVX2-only machine this module was written
on, and bf16 is 3x faster where it is native and 2-3x slower where it is not.
So the estimate comes from a short calibration on the machine that runs it, at the
experiment's own settings, of the three costs of one training env step on one thread:

* the env: steps of the experiment's walker body under uniform random actions, resets
  included (training resets too), on a mid-box task;
* the agent's per-step work: an exploration action from the policy and the store of
  the transition (:meth:`SACAgent.act` and :meth:`SACAgent.observe`, with no update due);
* one gradient step (:meth:`SACAgent.update`) at the experiment's network sizes, batch
  size, entropy tuning and precision, the latter resolved for this machine as an agent
  resolves it (:func:`~student_worker.sac.config.resolve_precision`).

They combine as ``benchmarks/sac_speed.py`` reasons about training: an env step costs the
env, the agent's step and ``gradient_steps / train_freq`` of a gradient step (the
schedule's ratio; ``"episode_end"`` rounds it up once per episode, a negligible
difference). Each cost is the median of short timed blocks, so that a neighbour's burst on
a shared machine moves it less than a mean. The replay buffer is capped
(:attr:`Budget.buffer_size`): a 2M-row buffer would cost seconds to fill and changes
nothing in a gradient step but which rows the batch copies.

The result is cached in a small JSON file, keyed on everything that moves these costs:
the CPU model and its vector/matrix flags, the torch version, the precision and the SAC
settings that size the work (not the learning rate or the discount, which cost nothing).
A corrupt or unreadable cache is ignored and measured anew. Nothing here reads the
environment: the entry point passes the cache path (:func:`default_cache_path` builds the
usual one from a mapping it is given). Like the env and the learner, this module imports
neither Ray nor gRPC; torch and gymnasium are imported only when a measurement runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import statistics
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from student_worker.hardware import cpu_flags, cpu_model, describe
from student_worker.sac.config import UpdateSchedule

__all__ = [
    "CACHE_FORMAT",
    "SPEED_CPU_FLAGS",
    "Budget",
    "Calibration",
    "CalibrationSettings",
    "calibrated",
    "default_cache_path",
    "measure",
]

CACHE_FORMAT = 1
"""Version of the procedure and of the cache file; a change re-measures every machine."""

SPEED_CPU_FLAGS = (
    "avx",
    "avx2",
    "fma",
    "avx512f",
    "avx512bw",
    "avx512_vnni",
    "avx512_bf16",
    "amx_tile",
    "amx_bf16",
)
"""``/proc/cpuinfo`` flags that change which kernels torch runs; part of the cache key (two
CPUs of one model name can differ, e.g. a VM that hides AVX-512)."""

_BLOCK = 100
"""Env or agent steps per timed block."""

ResolvedPrecision = Literal["fp32", "bf16"]


@dataclass(frozen=True)
class CalibrationSettings:
    """What the measurement depends on: the walker body and the SAC settings that size the
    work, with the precision already resolved for this machine."""

    walker: str
    """Stump Tracks body, ``"default"`` or ``"short"``."""
    hidden_sizes: tuple[int, ...]
    batch_size: int
    auto_entropy: bool
    precision: ResolvedPrecision
    """Never ``"auto"``: :meth:`from_sac` resolves it as an agent would."""
    train_freq: int
    gradient_steps: int
    update_schedule: UpdateSchedule
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"calibrate a resolved precision, not {self.precision!r}")

    @classmethod
    def from_sac(cls, sac: Mapping[str, Any], walker: str) -> CalibrationSettings:
        """The settings of an experiment's SAC overrides (``ExperimentSpec.sac``) on
        ``walker``, in the precision an agent built on this machine would use."""
        from student_worker.sac.config import SACConfig, resolve_precision

        config = resolve_precision(SACConfig.from_dict({**SACConfig().to_dict(), **sac}))
        if config.precision == "auto":  # resolve_precision never leaves it
            raise AssertionError("precision left unresolved")
        return cls(
            walker=walker,
            hidden_sizes=tuple(config.hidden_sizes),
            batch_size=config.batch_size,
            auto_entropy=config.auto_entropy,
            precision=config.precision,
            train_freq=config.train_freq,
            gradient_steps=config.gradient_steps,
            update_schedule=config.update_schedule,
            device=config.device,
        )

    @property
    def grad_steps_per_env_step(self) -> float:
        """Gradient steps per env step of the schedule (the paper's: 1 / 10)."""
        return self.gradient_steps / self.train_freq

    def key(self) -> dict[str, Any]:
        """The cache key: these settings, this CPU and this torch (its installed version,
        read without importing it: a cache hit costs no torch import)."""
        return {
            "format": CACHE_FORMAT,
            "cpu_model": cpu_model(),
            "cpu_flags": sorted(f for f in SPEED_CPU_FLAGS if f in cpu_flags()),
            "torch": importlib.metadata.version("torch"),
            "threads": 1,
            **dataclasses.asdict(self),
            "hidden_sizes": list(self.hidden_sizes),
        }


@dataclass(frozen=True)
class Budget:
    """How much the calibration measures. The defaults take 3-5 s at the paper's settings
    on one core (the gradient steps dominate); tests pass a smaller one."""

    env_steps: int = 1000
    """Timed env steps (in blocks of 100), after a warm-up of 50."""
    agent_steps: int = 200
    """Timed act-and-store steps of the agent (in blocks of 100)."""
    min_updates: int = 3
    """Timed gradient steps at least, after a warm-up of 2..."""
    max_updates: int = 30
    """...and at most..."""
    update_seconds: float = 2.0
    """...stopping at the first one past this many seconds of gradient steps."""
    buffer_size: int = 10_000
    """Replay buffer capacity of the calibration agent."""

    def __post_init__(self) -> None:
        if min(self.env_steps, self.agent_steps, self.min_updates, self.buffer_size) < 1:
            raise ValueError("every count of a calibration budget must be >= 1")
        if self.max_updates < self.min_updates:
            raise ValueError("max_updates must be >= min_updates")
        if self.agent_steps > self.env_steps:
            raise ValueError(
                "the agent is timed on the env's transitions: agent_steps <= env_steps"
            )


@dataclass(frozen=True)
class Calibration:
    """One measurement of this machine's training speed at some settings."""

    steps_per_s: float
    """Training env steps per second on one thread: env, agent and the schedule's share of
    a gradient step together. The estimate's rate."""
    env_steps_per_s: float
    """The env alone under random actions."""
    agent_ms: float
    """Acting and storing, per env step."""
    update_ms: float
    """One gradient step."""
    grad_steps_per_env_step: float
    precision: str
    machine: str
    """:func:`~student_worker.hardware.describe` of the machine measured."""
    measured_at: str
    """When, as an ISO 8601 UTC time."""
    took_s: float
    """Wall seconds the calibration took (imports and agent construction included)."""
    env_steps_timed: int
    updates_timed: int
    cached: bool = False
    """True when this came from the cache file, not from a measurement just now."""

    def to_dict(self) -> dict[str, Any]:
        """Plain data for the cache file (``cached`` is a property of a read, not stored)."""
        data = dataclasses.asdict(self)
        del data["cached"]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibration:
        """Inverse of :meth:`to_dict`, marked ``cached``; ``ValueError`` or ``TypeError`` on
        a record that is not one (missing, unknown or mistyped fields, a rate <= 0)."""
        types = {f.name: str(f.type) for f in dataclasses.fields(cls) if f.name != "cached"}
        if set(data) != set(types):
            raise ValueError(f"a calibration record has the fields {sorted(types)}")
        kwargs: dict[str, Any] = {}
        for name, value in data.items():
            allowed = _JSON_TYPES[types[name]]
            if isinstance(value, bool) or not isinstance(value, allowed):
                raise TypeError(f"calibration field {name} is not a {types[name]}")
            kwargs[name] = float(data[name]) if types[name] == "float" else data[name]
        if not kwargs["steps_per_s"] > 0:
            raise ValueError("a calibration's rate must be > 0")
        return cls(**kwargs, cached=True)

    @property
    def measured_on(self) -> str:
        """The date of the measurement, ``YYYY-MM-DD``."""
        return self.measured_at[:10]


_JSON_TYPES: dict[str, tuple[type, ...]] = {"float": (int, float), "int": (int,), "str": (str,)}
"""What JSON gives back for each annotated field type of :class:`Calibration`."""


def default_cache_path(environ: Mapping[str, str], home: Path) -> Path:
    """``$XDG_CACHE_HOME/classroom/calibration.json``, or ``~/.cache/classroom/...`` when
    ``XDG_CACHE_HOME`` is unset or relative (as the XDG spec says to treat it). Entry
    points pass their ``os.environ`` and ``Path.home()``."""
    xdg = environ.get("XDG_CACHE_HOME", "")
    root = Path(xdg) if xdg and Path(xdg).is_absolute() else home / ".cache"
    return root / "classroom" / "calibration.json"


def calibrated(
    settings: CalibrationSettings,
    cache: Path | None,
    budget: Budget | None = None,
    on_measure: Callable[[], None] | None = None,
) -> Calibration:
    """The cached calibration of ``settings`` on this machine, or a fresh one (then stored).

    ``cache`` None measures every time and stores nothing. ``on_measure`` is called just
    before a measurement (the CLI says that a few seconds of calibration follow). A cache
    file that cannot be written is left alone: the measurement is still returned.
    """
    key = settings.key()
    entries = _read_entries(cache) if cache is not None else {}
    found = _lookup(entries, key)
    if found is not None:
        return found
    if on_measure is not None:
        on_measure()
    result = measure(settings, budget or Budget())
    if cache is not None:
        entries[_digest(key)] = {"key": key, "result": result.to_dict()}
        with contextlib.suppress(OSError):
            _write_entries(cache, entries)
    return result


def measure(settings: CalibrationSettings, budget: Budget) -> Calibration:
    """Measure ``settings`` on this machine now, on one torch and one BLAS thread (the
    process's thread settings are restored afterwards)."""
    start = time.perf_counter()
    with _one_thread():
        import gymnasium

        import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)

        with contextlib.closing(gymnasium.make("StumpTracks-v0", walker=settings.walker)) as env:
            transitions, env_s = _time_env(env, budget.env_steps)
            agent = _agent(env, settings, budget)
        agent_s = _time_agent(agent, transitions[: budget.agent_steps])
        for transition in transitions[budget.agent_steps :]:  # more rows to sample from
            agent.buffer.add(*transition[:5])
        update_times = _time_updates(agent, budget)
    update_s = statistics.median(update_times)
    step_s = env_s + agent_s + settings.grad_steps_per_env_step * update_s
    return Calibration(
        steps_per_s=1.0 / step_s,
        env_steps_per_s=1.0 / env_s,
        agent_ms=1e3 * agent_s,
        update_ms=1e3 * update_s,
        grad_steps_per_env_step=settings.grad_steps_per_env_step,
        precision=settings.precision,
        machine=describe(settings.device),
        measured_at=datetime.now(UTC).isoformat(timespec="seconds"),
        took_s=time.perf_counter() - start,
        env_steps_timed=budget.env_steps,
        updates_timed=len(update_times),
    )


Transition = tuple[Any, Any, float, Any, bool, bool]
"""``(obs, action, reward, next_obs, terminated, truncated)``."""


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """One torch intra-op thread and one BLAS/OpenMP thread, as a worker of one CPU runs;
    the previous settings come back on exit (the caller's process is not ours to keep)."""
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    try:
        with threadpool_limits(limits=1):
            torch.set_num_threads(1)
            yield
    finally:
        torch.set_num_threads(before)


def _time_env(env: Any, steps: int) -> tuple[list[Transition], float]:
    """Seconds per env step under seeded uniform random actions (median of blocks), and
    the transitions, for the agent's timing and its buffer."""
    import numpy as np

    from student_worker.envs import TASK_HIGH, TASK_LOW

    middle = (TASK_LOW + TASK_HIGH) / 2  # a curriculum draws tasks all over the box
    options = {"stump_height": float(middle[0]), "stump_spacing": float(middle[1])}
    obs, _ = env.reset(seed=0, options=options)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    transitions: list[Transition] = []
    block_s: list[float] = []
    warmup = 50  # the wrappers' first-call checks
    for block in _blocks(warmup + steps, warmup):
        actions = rng.uniform(low, high, size=(block, len(low))).astype(np.float32)
        begin = time.perf_counter()
        for action in actions:
            next_obs, reward, terminated, truncated, _ = env.step(action)
            transitions.append((obs, action, float(reward), next_obs, terminated, truncated))
            obs = env.reset()[0] if terminated or truncated else next_obs
        block_s.append((time.perf_counter() - begin) / block)
    return transitions[warmup:], statistics.median(block_s[1:])


def _blocks(total: int, first: int) -> list[int]:
    """``total`` split into ``first`` (an untimed warm-up), then blocks of :data:`_BLOCK`."""
    rest = total - first
    return [first] + [_BLOCK] * (rest // _BLOCK) + ([rest % _BLOCK] if rest % _BLOCK else [])


def _agent(env: Any, settings: CalibrationSettings, budget: Budget) -> Any:
    """A SAC agent at ``settings`` that acts from its policy at once and never updates by
    itself (the calibration calls :meth:`update` when it times it)."""
    from student_worker.sac.config import SACConfig
    from student_worker.sac.loop import agent_for_env

    config = SACConfig(
        hidden_sizes=settings.hidden_sizes,
        batch_size=settings.batch_size,
        auto_entropy=settings.auto_entropy,
        precision=settings.precision,
        train_freq=settings.train_freq,
        gradient_steps=settings.gradient_steps,
        update_schedule=settings.update_schedule,
        device=settings.device,
        buffer_size=budget.buffer_size,
        random_steps=0,
        update_after=2**62,
        num_threads=1,
    )
    return agent_for_env(env, config=config, seed=0)


def _time_agent(agent: Any, transitions: list[Transition]) -> float:
    """Seconds per env step of acting and storing (median of blocks)."""
    block_s: list[float] = []
    for i in range(0, len(transitions), _BLOCK):
        block = transitions[i : i + _BLOCK]
        begin = time.perf_counter()
        for obs, action, reward, next_obs, terminated, truncated in block:
            agent.act(obs)
            agent.observe(obs, action, reward, next_obs, terminated, truncated)
        block_s.append((time.perf_counter() - begin) / len(block))
    return statistics.median(block_s)


def _time_updates(agent: Any, budget: Budget) -> list[float]:
    """Seconds of each timed gradient step, after two untimed ones (lazy allocations)."""
    for _ in range(2):
        agent.update()
    times: list[float] = []
    while len(times) < budget.max_updates:
        begin = time.perf_counter()
        agent.update()
        times.append(time.perf_counter() - begin)
        if len(times) >= budget.min_updates and sum(times) >= budget.update_seconds:
            break
    return times


def _digest(key: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _read_entries(path: Path) -> dict[str, Any]:
    """The cache file's entries; empty when it is missing, unreadable or not ours."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("format") != CACHE_FORMAT:
        return {}
    entries = data.get("entries")
    return dict(entries) if isinstance(entries, dict) else {}


def _lookup(entries: Mapping[str, Any], key: dict[str, Any]) -> Calibration | None:
    """The entry stored for ``key``, if it is there, is for this very key and parses."""
    entry = entries.get(_digest(key))
    if not isinstance(entry, dict) or entry.get("key") != key:
        return None
    record = entry.get("result")
    if not isinstance(record, dict):
        return None
    try:
        return Calibration.from_dict(record)
    except (TypeError, ValueError):
        return None


def _write_entries(path: Path, entries: Mapping[str, Any]) -> None:
    """Replace the cache file as a whole (a reader never sees half of one); drop any
    entry that does not look like one, which a corrupt file may have left."""
    kept = {k: v for k, v in entries.items() if isinstance(v, dict) and "key" in v}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"format": CACHE_FORMAT, "entries": kept}, indent=1) + "\n")
    os.replace(tmp, path)
