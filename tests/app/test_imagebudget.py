"""The process-wide budget for decoded image memory (finding: a 420 KB PNG declaring
12000 x 12000 px cost ~0.5 GB per upload and ~1.2 GB per /predict, six in parallel
peaked at 7.7 GB, and the memory stayed with the process)."""

from __future__ import annotations

import io
import os
import threading
import time

import pytest
from PIL import Image

from app.imagebudget import (
    DECODE_NICENESS,
    MB,
    BudgetBusy,
    ImageMemoryBudget,
    declared_pixels,
    run_at_low_priority,
)
from ml.imageio import load_image
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import png_bytes


def test_work_waits_for_memory_then_runs() -> None:
    budget = ImageMemoryBudget(100 * MB, max_waiting=4, wait_s=5)
    held = budget.acquire(80 * MB)
    got: list[float] = []

    def second() -> None:
        with budget.hold(50 * MB):
            got.append(time.monotonic())

    thread = threading.Thread(target=second)
    thread.start()
    time.sleep(0.2)
    assert got == [] and budget.waiting == 1
    released = time.monotonic()
    budget.release(held)
    thread.join(5)
    assert got and got[0] >= released
    assert budget.in_use == 0 and budget.peak <= 100 * MB


def test_past_the_queue_or_the_wait_work_is_refused() -> None:
    budget = ImageMemoryBudget(10 * MB, max_waiting=1, wait_s=0.3)
    held = budget.acquire(10 * MB)

    def wait_in_vain() -> None:
        with pytest.raises(BudgetBusy):
            budget.acquire(MB)

    waiter = threading.Thread(target=wait_in_vain)
    waiter.start()
    time.sleep(0.05)
    with pytest.raises(BudgetBusy, match="already waiting") as refused:
        budget.acquire(MB)
    assert refused.value.retry_after >= 1
    waiter.join(5)
    with pytest.raises(BudgetBusy, match="waited too long"):
        budget.acquire(MB)
    budget.release(held)
    # An image larger than the whole budget runs alone rather than never.
    with budget.hold(50 * MB):
        assert budget.in_use == 10 * MB


def bomb_png(width: int, height: int) -> bytes:
    """A small PNG of a large flat image, with one byte after IEND so that the upload
    check cannot settle it structurally and must decode it."""
    out = io.BytesIO()
    Image.new("RGB", (width, height), (0, 90, 60)).save(out, format="PNG")
    return out.getvalue() + b"\0"


def test_declared_pixels_reads_the_header_only() -> None:
    data = bomb_png(3000, 2000)
    assert len(data) < 100_000
    assert declared_pixels(data, fallback=7) == 6_000_000
    assert declared_pixels(b"not an image", fallback=7) == 7


def test_large_png_derivative_holds_one_full_size_copy() -> None:
    # A palette PNG: converting it to RGB at full size would be a second, 3x larger copy.
    out = io.BytesIO()
    Image.new("P", (4000, 3000), 3).save(out, format="PNG")
    loaded = load_image(out.getvalue(), reduce_to=(256, 192))
    assert loaded.image.mode == "RGB" and loaded.image.size == (267, 200)
    assert (loaded.width, loaded.height) == (4000, 3000)


def test_rotated_png_stays_upright_when_reduced() -> None:
    image = Image.new("RGB", (400, 200), (0, 0, 0))
    image.paste((255, 0, 0), (0, 0, 40, 40))  # a red corner, top left
    exif = Image.Exif()
    exif[0x0112] = 6  # shown rotated 90 degrees clockwise
    out = io.BytesIO()
    image.save(out, format="PNG", exif=exif)
    full = load_image(out.getvalue()).image
    small = load_image(out.getvalue(), reduce_to=(50, 100)).image
    assert full.size == (200, 400) and small.size == (50, 100)
    # The red corner lands in the same place either way (top right after rotation).
    assert full.getpixel((190, 10))[0] > 200 and small.getpixel((47, 2))[0] > 200


def _project(api: Api) -> tuple[dict[str, str], int]:
    owner = api.user("owner@example.org")
    return owner, api.project(owner)["id"]


def test_uploads_share_the_budget_and_refuse_past_it(api: Api) -> None:
    owner, pid = _project(api)
    budget: ImageMemoryBudget = api.app.state.image_budget
    budget.limit, budget.wait_s, budget.max_waiting = 64 * MB, 10, 4
    bombs = [("files", (f"b{n}.png", bomb_png(3000, 2000 + n), "image/png")) for n in range(3)]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=bombs, headers=owner)
    assert out.status_code == 200, out.text
    # The three 24 MB decodes took turns; the budget never went past its limit.
    assert [f["status"] for f in out.json()["files"]] == ["stored"] * 3
    assert 0 < budget.peak <= budget.limit
    # While the memory is taken, a file that needs decoding is refused with a reason
    # (not the whole request), and the request answers without a 5xx; a file whose
    # structure settles its check is never decoded, so it needs no image memory.
    budget.wait_s, budget.max_waiting = 0.3, 0
    held = budget.acquire(budget.limit)
    try:
        files = [
            ("files", ("late.png", bomb_png(3000, 1999), "image/png")),
            ("files", ("small.png", png_bytes(), "image/png")),
        ]
        out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=owner)
    finally:
        budget.release(held)
    assert out.status_code < 500, out.text
    late, small = out.json()["files"]
    assert late["status"] == "rejected" and "busy" in late["reason"]
    assert small["status"] == "stored", small
    assert budget.in_use == 0


def test_derivative_waits_then_answers_503_with_retry_after(api: Api) -> None:
    owner, pid = _project(api)
    files = [("files", ("big.png", bomb_png(3000, 2000), "image/png"))]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=owner)
    image_id = out.json()["files"][0]["image_id"]
    budget: ImageMemoryBudget = api.app.state.image_budget
    budget.wait_s = 0.3
    held = budget.acquire(budget.limit)
    try:
        busy = api.client.get(f"/api/v1/images/{image_id}/thumbnail", headers=owner)
    finally:
        budget.release(held)
    assert int(assert_problem(busy, 503) and busy.headers["retry-after"]) >= 1
    thumb = api.client.get(f"/api/v1/images/{image_id}/thumbnail", headers=owner)
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    # Once made, a derivative is served without touching the budget.
    held = budget.acquire(budget.limit)
    try:
        again = api.client.get(f"/api/v1/images/{image_id}/thumbnail", headers=owner)
    finally:
        budget.release(held)
    assert again.status_code == 200


def test_memory_is_handed_back_when_a_burst_ends(monkeypatch: pytest.MonkeyPatch) -> None:
    import app.imagebudget as imagebudget

    calls: list[int] = []

    def give_back() -> bool:
        calls.append(threading.get_ident())
        return True

    monkeypatch.setattr(imagebudget, "give_back_freed_memory", give_back)
    budget = ImageMemoryBudget(1024 * MB, max_waiting=4, wait_s=5)
    first, second = budget.acquire(200 * MB), budget.acquire(200 * MB)
    budget.release(first)
    assert calls == [] and budget.given_back is None  # still busy: nothing to give back yet
    budget.release(second)
    assert budget.given_back is not None and budget.given_back.result(10) is True
    # On a thread of its own: the releasing thread may be the event loop.
    assert len(calls) == 1 and calls[0] != threading.get_ident()
    # Small decodes alone do not trim on every release.
    for _ in range(3):
        budget.release(budget.acquire(MB))
    assert len(calls) == 1


def test_decoding_threads_run_at_a_lower_priority() -> None:
    def own_priority() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    assert run_at_low_priority(own_priority) >= DECODE_NICENESS
    # The calling thread keeps its own.
    assert own_priority() < DECODE_NICENESS
