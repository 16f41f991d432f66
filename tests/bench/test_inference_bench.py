"""The inference benchmark's bounds: probes that stop growing, runs that fit a budget."""

from __future__ import annotations

import time

import pytest
import torch

from bench.inference import Budget, Paired, matmul_gflops, runs_within, timed_paired


def test_matmul_probe_stops_at_the_first_size_that_is_slow() -> None:
    start = time.perf_counter()
    rate = matmul_gflops(torch.float32, torch.device("cpu"), max_call_s=0.0)
    assert rate > 0
    assert time.perf_counter() - start < 5  # only the 256 x 256 size ran


def test_runs_fit_the_time_given_and_never_drop_below_one() -> None:
    assert runs_within(10.0, 3, 100.0) == 3
    assert runs_within(40.0, 3, 100.0) == 2
    assert runs_within(500.0, 3, 100.0) == 1
    assert runs_within(0.0, 5, 1.0) == 5


def test_budget_says_what_it_skips(capsys: pytest.CaptureFixture[str]) -> None:
    budget = Budget(60.0)
    assert budget.allows(30.0, "something short")
    assert not budget.allows(120.0, "the long part")
    assert "skipped the long part" in capsys.readouterr().out


def test_paired_shares_compare_each_run_with_the_rate_measured_after_it() -> None:
    paired = timed_paired(lambda: None, 2, torch.float32, torch.device("cpu"))
    assert len(paired.seconds) == len(paired.rates) == 2
    assert all(rate > 0 for rate in paired.rates)
    fixed = Paired(seconds=[1.0, 2.0], rates=[100.0, 50.0])
    # 100 GFLOP in 1 s at 100 GFLOP/s and in 2 s at 50 GFLOP/s: both all of the rate.
    assert fixed.shares(100e9) == pytest.approx([1.0, 1.0])
