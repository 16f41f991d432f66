"""Which precision trains faster on this CPU: one SeaFeats step in fp32 and in bf16.

A training step at the service's defaults (a batch of 3 whole images of a 5 x 8 grid of
64 px cells through ResNet-18 and the head, loss, backward, Adam), timed in plain fp32
and under CPU bf16 autocast (both with the trainers' channels-last weights, and fp32
once more with contiguous ones), median of ``--runs`` after a warm-up, with what
``ml.device.autocast_dtype`` picks here. Processors with bf16 matrix units (AMX,
AVX-512 BF16) should gain; without them bf16 is emulated and loses by a wide margin.

    .venv/bin/python -m bench.precision --runs 5
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time
from typing import Any

import torch
import torch.nn.functional as F

from ml.device import autocast_dtype, cpu_has_fast_bf16, cpu_model
from ml.models import create_model


def step_seconds(
    bf16: bool, runs: int, batch: int, cell: int, backbone: str, channels_last: bool = True
) -> list[float]:
    torch.manual_seed(0)
    model = create_model(4, backbone=backbone).train()
    if channels_last:  # as the trainers place it (ml.training.runtime.place_model)
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    images = torch.randn(batch, 3, 5 * cell, 8 * cell)
    targets = torch.randint(0, 4, (batch * 40,))
    times = []
    for index in range(runs + 1):
        started = time.perf_counter()
        context: Any = (
            torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        )
        with context:
            logits = model.forward_grid(images, 5, 8)
        loss = F.cross_entropy(logits.float().reshape(-1, 4), targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if index:  # the first step warms up oneDNN's kernels
            times.append(time.perf_counter() - started)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--batch", type=int, default=3)
    parser.add_argument("--cell", type=int, default=64, help="px per grid cell")
    parser.add_argument("--backbone", default="resnet18")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"{cpu_model()}; bf16 units: {cpu_has_fast_bf16()}; torch threads "
        f"{torch.get_num_threads()}; load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    medians = {}
    for bf16, channels_last in ((False, False), (False, True), (True, True)):
        times = step_seconds(bf16, args.runs, args.batch, args.cell, args.backbone, channels_last)
        name = ("bf16" if bf16 else "fp32") + ("" if channels_last else " contiguous")
        medians[name] = statistics.median(times)
        print(
            f"{args.backbone} SeaFeats step, batch {args.batch} at {args.cell} px cells, "
            f"{name}: median {medians[name]:.3f} s (min {min(times):.3f}, n={len(times)})",
            flush=True,
        )
    picked = autocast_dtype(torch.device("cpu"))
    print(
        f"fp32 channels-last / contiguous step time: "
        f"{medians['fp32'] / medians['fp32 contiguous']:.2f} (the trainers use channels-last)"
    )
    print(
        f"bf16 / fp32 step time: {medians['bf16'] / medians['fp32']:.2f}; the trainers pick "
        f"{'bf16' if picked is not None else 'fp32'} here"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
