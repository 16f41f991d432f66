"""Names of model kinds, inference paths and precisions, free of heavy imports.

The CLI builds its argument parser from these; keeping them apart from ``ml.bundle``
and ``ml.predict`` means ``seagrass --help`` does not have to import torch.
"""

MODEL_KINDS: tuple[str, ...] = ("seafeats", "seaclip")
INFERENCE_PATHS: tuple[str, ...] = ("patch", "whole")
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")
