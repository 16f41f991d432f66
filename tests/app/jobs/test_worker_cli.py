"""``seagrass worker`` argument handling and the thread budget (no processes started)."""

from __future__ import annotations

import pytest

from app.cli import build_parser
from app.queue import QueueSettings, celery_config
from app.worker_cli import parse_queues, thread_budget, worker_command
from ml.errors import SeagrassError


def test_queues_are_checked() -> None:
    assert parse_queues("cpu, train,cpu") == ["cpu", "train"]
    for bad in ("", ",", "gpu", "cpu;rm -rf /", "../train"):
        with pytest.raises(SeagrassError, match="queue"):
            parse_queues(bad)


def test_worker_command_runs_celery_on_the_worker_app() -> None:
    argv = worker_command(["train"], concurrency=2, pool="solo")
    assert argv[1:6] == ["-m", "celery", "-A", "worker.celery_app", "worker"]
    assert (
        argv[argv.index("--queues") + 1] == "train" and argv[argv.index("--concurrency") + 1] == "2"
    )
    with pytest.raises(SeagrassError, match="concurrency"):
        worker_command(["cpu"], concurrency=0)
    with pytest.raises(SeagrassError, match="pool"):
        worker_command(["cpu"], pool="gevent; echo")


def test_cli_registers_worker() -> None:
    args = build_parser().parse_args(["worker", "--queues", "inference", "--concurrency", "3"])
    assert args.queues == "inference" and args.concurrency == 3


def test_thread_budget_splits_the_cores() -> None:
    assert thread_budget(QueueSettings(), cores=2) == (1, 1)
    assert thread_budget(QueueSettings(), cores=16) == (8, 8)
    assert thread_budget(QueueSettings(worker_torch_threads=3, api_torch_threads=2), cores=16) == (
        2,
        3,
    )


def test_task_settings_survive_failure() -> None:
    redis = celery_config(
        QueueSettings(
            broker_url="redis://h:6379/0", task_soft_time_limit_s=90, task_time_limit_s=100
        )
    )
    assert redis["task_acks_late"] and redis["task_reject_on_worker_lost"]
    assert redis["worker_prefetch_multiplier"] == 1
    assert redis["broker_transport_options"]["visibility_timeout"] > redis["task_time_limit"]
    assert redis["task_soft_time_limit"] <= redis["task_time_limit"]
    assert redis["result_backend"] == "redis://h:6379/0"
    with pytest.raises(ValueError, match="SOFT_TIME_LIMIT"):
        QueueSettings(task_soft_time_limit_s=200, task_time_limit_s=100)
    with pytest.raises(ValueError, match="STALE_AFTER"):
        QueueSettings(job_heartbeat_s=5, job_stale_after_s=6)
    embedded = celery_config(QueueSettings(broker_url=""))
    assert embedded["broker_url"] == "seagrassfs://"
    options = embedded["broker_transport_options"]
    assert options["data_folder_in"] == options["data_folder_out"] and options["store_processed"]


PAD = 1 << 20  # large messages widen the window between creating and writing a file


def _produce(broker_dir: str, offset: int, count: int) -> None:
    """One producer process publishing ``count`` large messages to queue "race"."""
    from kombu import Connection

    conf = celery_config(QueueSettings(broker_url="", broker_dir=broker_dir))
    with Connection(conf["broker_url"], transport_options=conf["broker_transport_options"]) as conn:
        queue = conn.SimpleQueue("race")
        for i in range(count):
            queue.put({"n": offset + i, "pad": "x" * PAD})
        queue.close()


def test_embedded_broker_never_delivers_a_partial_message(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Producer processes (as the API and workers are) and a consumer racing on the
    embedded broker: every message arrives whole, exactly once (the stock filesystem
    transport can hand out empty files)."""
    import multiprocessing

    from kombu import Connection

    from app.queue import ensure_embedded_folders

    settings = QueueSettings(broker_url="", broker_dir=tmp_path / "broker")
    ensure_embedded_folders(settings)
    conf = celery_config(settings)
    sent = 90
    # Bind the queue once up front: kombu's filesystem transport is not safe for
    # threads of one process binding at the same moment; the service binds once per
    # process, and the race under test is between processes writing and reading files.
    with Connection(conf["broker_url"], transport_options=conf["broker_transport_options"]) as conn:
        conn.SimpleQueue("race").close()
    context = multiprocessing.get_context("fork")
    producers = [
        context.Process(target=_produce, args=(str(tmp_path / "broker"), k * 1000, sent // 3))
        for k in range(3)
    ]
    for producer in producers:
        producer.start()
    got: list[int] = []
    with Connection(conf["broker_url"], transport_options=conf["broker_transport_options"]) as conn:
        queue = conn.SimpleQueue("race")
        while len(got) < sent:
            message = queue.get(timeout=20)
            assert message.payload["pad"] == "x" * PAD
            got.append(message.payload["n"])
            message.ack()
        queue.close()
    for producer in producers:
        producer.join(timeout=20)
        assert producer.exitcode == 0
    assert sorted(got) == sorted(k * 1000 + i for k in range(3) for i in range(sent // 3))


def test_embedded_broker_keeps_every_message_from_threads_of_one_process(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The API sends from many request threads at once through one client: kombu's
    filesystem transport binds queues with an unlocked read-modify-write of a file, so
    without the client's lock some sends were silently dropped."""
    import threading
    import uuid

    from app.queue import QueueClient, embedded_folders, make_celery

    settings = QueueSettings(broker_url="", broker_dir=tmp_path / "broker")
    threads, per_thread = 8, 6
    # A fresh client and fresh broker folder, so the first sends race on the binding.
    client = QueueClient(settings=settings, celery=make_celery(settings, results=False))
    start = threading.Barrier(threads)
    errors: list[BaseException] = []

    def send_some() -> None:
        try:
            start.wait()
            for _ in range(per_thread):
                client.send("seagrass.export", {"job_id": 1}, str(uuid.uuid4()))
        except BaseException as exc:  # reported below
            errors.append(exc)

    workers = [threading.Thread(target=send_some) for _ in range(threads)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(timeout=60)
    assert not errors
    messages = list(embedded_folders(settings)["messages"].glob("*.cpu.msg"))
    assert len(messages) == threads * per_thread
