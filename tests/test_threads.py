"""Thread defaults (savla_cli/infra/threads.py): an explicit count wins, then $OMP_NUM_THREADS, then the
cores the load average leaves free; llvmpipe's count follows the same rule."""

from __future__ import annotations

import os

import pytest

from savla_cli.infra import threads as T


@pytest.fixture
def machine(monkeypatch):
    """set(cpus=, load=): a machine with `cpus` cores and 1-minute load `load` (None: no load
    average), $OMP_NUM_THREADS and LP_NUM_THREADS unset, the cached first reading forgotten."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)

    def set_(cpus: int, load: float | None):
        def getloadavg():
            if load is None:
                raise OSError("no load average here")
            return (load, load, load)

        monkeypatch.setattr(os, "cpu_count", lambda: cpus)
        monkeypatch.setattr(os, "getloadavg", getloadavg)
        T.start_load.cache_clear()

    yield set_
    T.start_load.cache_clear()


@pytest.mark.parametrize(
    "cpus,load,cap,want",
    [
        (2, 0.0, None, 1),  # an idle 2-core machine: one thread, the other core kept free
        (2, 1.1, None, 1),  # one busy process beside us: one thread, not two that wait on each other
        (2, 2.7, None, 1),  # overloaded: never fewer than one
        (16, 3.4, None, 12),
        (16, 0.0, None, 15),
        (16, 0.2, 2, 2),  # the cap (cache-features' 2)
        (4, 1.6, None, 1),  # rounds to 2 busy cores, one kept free
    ],
)
def test_default_threads_take_the_cores_the_load_leaves_free(machine, cpus, load, cap, want):
    machine(cpus, load)
    assert T.default_threads(cap) == want


def test_default_threads_without_a_load_average_is_one(machine):
    machine(8, None)
    assert T.start_load() is None and T.default_threads() == 1


def test_omp_num_threads_wins_over_the_load_when_it_is_a_positive_integer(machine, monkeypatch):
    machine(2, 1.0)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert T.default_threads() == 3 and T.default_threads(cap=2) == 3  # an explicit setting, not capped
    for unset in ("", "zero", "0", "-2"):
        monkeypatch.setenv("OMP_NUM_THREADS", unset)
        assert T.default_threads() == 1  # the load-aware choice: one of two cores is busy


def test_the_load_is_read_once_before_our_own_work_counts(machine, monkeypatch):
    machine(4, 0.0)
    assert T.default_threads() == 3
    monkeypatch.setattr(os, "getloadavg", lambda: (2.0, 2.0, 2.0))  # later, our own work shows in the average
    assert T.default_threads() == 3


def test_an_explicit_count_wins(machine, monkeypatch):
    import torch

    machine(2, 1.0)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    before = torch.get_num_threads()
    try:
        assert T.set_threads(2) == 2 and torch.get_num_threads() == 2  # --threads 2
        assert T.set_threads(None) == 1 and torch.get_num_threads() == 1  # no flag: the default
    finally:
        torch.set_num_threads(before)


def test_render_threads_follow_the_default_unless_set(machine, monkeypatch):
    machine(2, 1.0)
    assert T.set_render_threads() == "1" and os.environ["LP_NUM_THREADS"] == "1"
    monkeypatch.setenv("LP_NUM_THREADS", "2")
    assert T.set_render_threads() == "2"  # set by the user (or a worker): kept
