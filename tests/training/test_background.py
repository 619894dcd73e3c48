"""Background tasks: a forked snapshot's result comes back, failures come back named."""

from __future__ import annotations

import os
import sys
import tempfile
import time

import pytest
import torch

from cimorl.errors import ConfigError
from cimorl.training.background import (
    BackgroundError,
    BackgroundTask,
    fork_available,
    pick_background,
)

pytestmark = pytest.mark.skipif(not fork_available(), reason="needs os.fork")


def _leftovers() -> set[str]:
    return {n for n in os.listdir(tempfile.gettempdir()) if n.startswith("cimorl-background-")}


def test_the_child_computes_on_the_snapshot_taken_when_it_started():
    box = {"weights": torch.arange(3.0)}
    task = BackgroundTask(lambda: box["weights"].sum().item())
    box["weights"] += 10  # the parent goes on changing its tensors
    assert task.result() == 3.0
    assert box["weights"].sum().item() == 33.0


def test_draws_in_the_child_leave_the_parents_random_stream_alone():
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    drawn = BackgroundTask(lambda: torch.rand(1000)).result()
    assert drawn.shape == (1000,)
    assert torch.equal(torch.rand(3), expected)


def test_a_failure_in_the_child_is_raised_with_its_traceback():
    before = _leftovers()

    def broken():
        raise ValueError("no such weight")

    task = BackgroundTask(broken, "the evaluation at iteration 5")
    with pytest.raises(
        BackgroundError, match=r"iteration 5 failed(.|\n)*ValueError: no such weight"
    ):
        task.result()
    assert _leftovers() == before


def test_a_result_that_does_not_pickle_is_an_error_not_a_hang():
    with pytest.raises(BackgroundError, match="pickle"):
        BackgroundTask(lambda: lambda: None).result()


def test_a_child_that_dies_without_a_result_is_named_with_its_exit_code():
    with pytest.raises(BackgroundError, match="exit code 3"):
        BackgroundTask(lambda: os._exit(3)).result()


def test_running_turns_false_once_done_and_cancel_stops_a_long_child():
    quick = BackgroundTask(lambda: 7)
    deadline = time.monotonic() + 30
    while quick.running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not quick.running and quick.result() == 7
    before = _leftovers()
    slow = BackgroundTask(lambda: time.sleep(60))
    assert slow.running
    start = time.monotonic()
    slow.cancel()
    assert time.monotonic() - start < 10 and not slow.running
    with pytest.raises(BackgroundError, match="cancelled"):
        slow.result()
    assert _leftovers() <= before


@pytest.mark.parametrize(
    ("setting", "device", "threads", "in_process", "expected"),
    [
        ("auto", "cpu", 1, True, (os.cpu_count() or 1) > 1),
        ("auto", "cpu", 1, False, False),  # worker processes use the cores already
        ("auto", "cpu", os.cpu_count() or 1, True, False),  # no core left
        ("auto", "cuda", 1, True, False),  # a forked child cannot use CUDA
        ("false", "cpu", 1, True, False),
        ("true", "cpu", 64, False, True),  # asked for: on, whatever the cores
        (True, "cpu", 1, True, True),  # Hydra reads `true` as a bool
    ],
)
def test_pick_background(setting, device, threads, in_process, expected):
    got = pick_background(
        setting, device=device, threads=threads, collector_spares_cores=in_process
    )
    assert got is expected


def test_pick_background_refuses_what_cannot_work(monkeypatch):
    with pytest.raises(ConfigError, match=r"experiment\.eval_background.*'sometimes'"):
        pick_background("sometimes", device="cpu", threads=1, collector_spares_cores=True)
    with pytest.raises(ConfigError, match="device 'cuda:0'"):
        pick_background("true", device="cuda:0", threads=1, collector_spares_cores=True)
    monkeypatch.setattr(sys, "platform", "darwin")
    assert not pick_background("auto", device="cpu", threads=1, collector_spares_cores=True)
    with pytest.raises(ConfigError, match=r"os\.fork"):
        pick_background("true", device="cpu", threads=1, collector_spares_cores=True)
