"""CPU feature detection: bf16 counts as native only with AMX-BF16 or AVX512-BF16."""

from __future__ import annotations

import warnings

import pytest

from student_worker import hardware
from student_worker.hardware import describe, other_cpu_notice
from tests.student_worker.sac_helpers import tiny_agent


@pytest.mark.parametrize(
    ("flags", "native"),
    [
        ({"avx2", "fma"}, False),
        ({"avx2", "avx512f", "avx512bw"}, False),  # AVX-512 alone: emulated, 2-3x slower
        ({"avx512f", "avx512_bf16"}, True),
        ({"avx512f", "amx_tile", "amx_bf16"}, True),
    ],
)
def test_bf16_is_native_only_with_bf16_units(monkeypatch, flags, native):
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset(flags))
    assert hardware.bf16_is_native("cpu") is native
    assert ("no native bf16" in hardware.describe()) is not native


def test_this_machine_is_described_with_its_model():
    line = hardware.describe()
    assert hardware.cpu_model() in line and "bf16" in line


def test_bf16_without_native_units_warns_that_it_is_slower(monkeypatch):
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx2"}))
    with pytest.warns(RuntimeWarning, match="without native bf16"):
        tiny_agent(precision="bf16")
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"amx_bf16"}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tiny_agent(precision="bf16")
        tiny_agent(precision="fp32")


@pytest.mark.parametrize(("flags", "chosen"), [({"avx2"}, "fp32"), ({"avx512_bf16"}, "bf16")])
def test_auto_precision_is_bf16_only_where_native_and_resumes_as_chosen(
    monkeypatch, tmp_path, flags, chosen
):
    from student_worker.sac.checkpoint import load_agent, save_agent

    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset(flags))
    agent = tiny_agent(precision="auto")
    assert agent.config.precision == chosen
    save_agent(agent, tmp_path / "ckpt")
    # Resumed on a machine of the other kind, the run keeps the precision it started with.
    other = {"avx2"} if chosen == "bf16" else {"amx_bf16"}
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset(other))
    assert load_agent(tmp_path / "ckpt").config.precision == chosen


def test_a_resume_on_another_kind_of_cpu_says_what_it_means():
    here = describe()
    assert other_cpu_notice(here, here) == ""
    # A folder from before the hardware was recorded, or a damaged record: nothing to say.
    assert other_cpu_notice(None, here) == other_cpu_notice(3, here) == ""
    notice = other_cpu_notice("Intel Xeon (avx2, avx512f; no native bf16)", here)
    assert "Intel Xeon" in notice and here in notice and "not bit for bit" in notice
