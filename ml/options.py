"""Names of model kinds, inference paths and precisions, free of heavy imports.

The CLI builds its argument parser from these; keeping them apart from ``ml.bundle``
and ``ml.predict`` means ``seagrass --help`` does not have to import torch.
"""

MODEL_KINDS: tuple[str, ...] = ("seafeats", "seaclip")
INFERENCE_PATHS: tuple[str, ...] = ("patch", "whole")
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")

# How many pseudo-labelled cells one reviewed cell counts for when a model is
# fine-tuned on corrections (the train jobs' default). Measured in bench/loop.py (3
# seeds): with 5 % of cells corrected, weight 5 added 5.4 F1 points over the same
# fine-tune without corrections, weight 1 added 2.4; weight 20 did worse.
REVIEWED_WEIGHT = 5.0

# The SeaFeats recipe every entry point starts from: ``train_seafeats``'s defaults, the
# ``train seafeats`` CLI and (through these names) the service's train jobs. It is the
# service's recipe (10 epochs from random init at 64 px cells, templates from each cell
# encoded alone); 10 epochs keep a first map of 64 images within minutes on two CPU
# cores. The README's "Which recipe makes the best map" gives bench/recipes.py's figures
# for it and its alternatives, and what is still open.
SEAFEATS_EPOCHS = 10
SEAFEATS_INIT = "random"
SEAFEATS_PATCH_SIZE = 64
SEAFEATS_LR = 1e-4
SEAFEATS_BATCH_SIZE = 3
SEAFEATS_LABEL_FEATURES = "patch"
