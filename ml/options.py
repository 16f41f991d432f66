"""Names of inference paths, precisions and augmentations, and the training defaults,
free of heavy imports (the model kinds are ``ml.kinds``).

The CLI builds its argument parser from these; keeping them apart from ``ml.bundle``
and ``ml.predictor`` means ``seagrass --help`` does not have to import torch.
"""

INFERENCE_PATHS: tuple[str, ...] = ("patch", "whole")
# Whether prediction averages each model's logits over the photo as it is, mirrored
# left to right and upside down (test-time flips: three passes instead of one), chosen
# with bench/recipes.py on the hard survey (docs/benchmarks.md).
PREDICT_FLIPS = True
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")
# Training augmentation, one spelling for every trainer: none, random flips, flips with
# water colour casts, or the strong colour/contrast/blur/scale/flip set (the default
# when fine-tuning a bundle).
AUGMENTATIONS: tuple[str, ...] = ("none", "flip", "cast", "strong")

# How many pseudo-labelled cells one reviewed cell counts for when a model is
# fine-tuned on corrections (the train jobs' default), chosen with bench/loop.py
# (docs/benchmarks.md).
REVIEWED_WEIGHT = 5.0

# The encoder new SeaFeats and SeaCLIP models get, and where its weights start: the
# EfficientNet-Lite0 network from the ImageNet weights its PyPI package ships (no
# download), chosen with bench/recipes.py (docs/benchmarks.md). ``ml.models.BACKBONES``
# holds the other choices; "random" init and SimCLR encoders stay available for any
# backbone.
DEFAULT_BACKBONE = "efficientnet_lite0"
# The names of ``ml.models.BACKBONES`` (a test keeps them in step), for parsers.
BACKBONE_NAMES: tuple[str, ...] = ("efficientnet_lite0", "resnet18")
DEFAULT_INIT = "imagenet"
# What a bundle or encoder file that names no backbone holds: they were all ResNet-18
# (the paper's network) before the backbone became a choice.
LEGACY_BACKBONE = "resnet18"

# The SeaFeats recipe every entry point starts from: ``train_seafeats``'s defaults, the
# ``train seafeats`` CLI and (through these names) the service's train jobs: 10 epochs
# from the default backbone's ImageNet init at 64 px cells, templates from each cell
# encoded alone; 10 epochs keep a first map of 64 images within minutes on two CPU
# cores. docs/benchmarks.md gives bench/recipes.py's figures for it and its
# alternatives.
SEAFEATS_EPOCHS = 10
SEAFEATS_INIT = DEFAULT_INIT
SEAFEATS_PATCH_SIZE = 64
SEAFEATS_LR = 1e-4
SEAFEATS_BATCH_SIZE = 3
SEAFEATS_LABEL_FEATURES = "patch"
# A retraining that continues from the serving model after a review (the automatic
# trigger and Retrain now, train jobs' ``init: "active"``) is a short fine-tune instead:
# it starts from a trained model and has only the reviewed cells to take in. Head only
# (the encoder as Train left it): bench/finetune.py measured it keeping most of the
# 10-epoch retrain's gain in a small share of its time, and steadier from epoch to epoch
# than fine-tuning the encoder too (docs/benchmarks.md).
SEAFEATS_FINETUNE_EPOCHS = 2
SEAFEATS_FINETUNE_FREEZE_ENCODER = True
# Rounds of template refinement per epoch (0: the paper's templates, the mean of all
# cells of each image-level class; see ml.losses.refine_pseudo_labels; it stops early
# once no cell changes). docs/benchmarks.md says where it helped and where it lost.
SEAFEATS_REFINE_ROUNDS = 20
# What an image's tag says about its seagrass cells: "every" one is the tag's class, or
# the tag's class is "present" and a cell may match another seagrass class better.
TAG_RULES: tuple[str, ...] = ("every", "present")
SEAFEATS_TAG_RULE = "every"
# How SeaFeats encodes cells for its templates: each cell alone, or pooled from the
# whole-image pass (the paper's way).
LABEL_FEATURES: tuple[str, ...] = ("whole", "patch")
