"""Names of model kinds, inference paths and precisions, free of heavy imports.

The CLI builds its argument parser from these; keeping them apart from ``ml.bundle``
and ``ml.predict`` means ``seagrass --help`` does not have to import torch.
"""

MODEL_KINDS: tuple[str, ...] = ("seafeats", "seaclip")
INFERENCE_PATHS: tuple[str, ...] = ("patch", "whole")
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")

# How many pseudo-labelled cells one reviewed cell counts for when a model is
# fine-tuned on corrections (the train jobs' default). Measured in bench/loop.py:
# weight 1 leaves 5 % of corrected cells at 5 % of the loss, and the fine-tune gains no
# more than the same fine-tune without them; weight 5 makes them show.
REVIEWED_WEIGHT = 5.0
