"""Image work in niced child processes: where it runs, what comes back, a lost child."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator

import pytest

from app.imagebudget import DECODE_NICENESS
from app.workpool import WorkerLost, WorkPool
from ml.errors import ImageError
from ml.integrity import decoded_size
from tests.app.test_imagebudget import bomb_png
from tests.app.workpool_tasks import die, has_torch, where_and_how_nice


@pytest.fixture(scope="module")
def pool() -> Iterator[WorkPool]:
    work = WorkPool(1)
    yield work
    work.close()


def test_work_runs_in_a_child_process_at_a_lower_priority(pool: WorkPool) -> None:
    pid, niceness = pool.run(where_and_how_nice)
    assert pid != os.getpid()
    assert niceness >= DECODE_NICENESS
    # The API process keeps its own priority.
    assert os.getpriority(os.PRIO_PROCESS, 0) < DECODE_NICENESS
    # The same process serves the next call (it is not started per call).
    assert pool.run(where_and_how_nice)[0] == pid


def test_results_and_errors_come_back_as_they_were(pool: WorkPool) -> None:
    assert pool.run(decoded_size, bomb_png(3000, 2000), 10_000_000) == (3000, 2000)
    with pytest.raises(ImageError, match="corrupt or truncated"):
        pool.run(decoded_size, b"\x89PNG\r\n\x1a\n truncated", 10_000_000)


def test_a_killed_child_fails_its_call_and_the_next_call_gets_a_new_one(pool: WorkPool) -> None:
    before, _ = pool.run(where_and_how_nice)
    with pytest.raises(WorkerLost, match="retry"):
        pool.run(die)
    after, _ = pool.run(where_and_how_nice)
    assert after != before


def test_without_processes_the_work_runs_on_low_priority_threads() -> None:
    threads = WorkPool(0)
    try:
        pid, niceness = threads.run(where_and_how_nice)
        assert pid == os.getpid() and niceness >= DECODE_NICENESS
        # The calling thread keeps its own priority.
        assert where_and_how_nice()[1] < DECODE_NICENESS
    finally:
        threads.close()


def test_children_do_not_carry_the_parents_imports(pool: WorkPool) -> None:
    import torch  # noqa: F401  (the API process has it loaded)

    assert pool.run(decoded_size, bomb_png(64, 64), 10_000) == (64, 64)
    assert pool.run(has_torch) is False


def test_the_console_script_does_not_import_the_cli_until_it_runs() -> None:
    # multiprocessing re-runs the parent's main script in each child: for `seagrass
    # serve` that script must stay light.
    probe = "import sys, app.entry; print(sorted({'torch', 'app.cli'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
