"""Names of inference paths, precisions and augmentations, and the training defaults,
free of heavy imports (the model kinds are ``ml.kinds``).

The CLI builds its argument parser from these; keeping them apart from ``ml.bundle``
and ``ml.predict`` means ``seagrass --help`` does not have to import torch.
"""

INFERENCE_PATHS: tuple[str, ...] = ("patch", "whole")
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")
# Training augmentation, one spelling for every trainer: none, random flips, or the
# strong colour/contrast/blur/scale/flip set (the default when fine-tuning a bundle).
AUGMENTATIONS: tuple[str, ...] = ("none", "flip", "strong")

# How many pseudo-labelled cells one reviewed cell counts for when a model is
# fine-tuned on corrections (the train jobs' default). Measured in bench/loop.py (3
# seeds): with 5 % of cells corrected, weight 5 added 5.4 F1 points over the same
# fine-tune without corrections, weight 1 added 2.4; weight 20 did worse.
REVIEWED_WEIGHT = 5.0

# The encoder new SeaFeats and SeaCLIP models get, and where its weights start: the
# EfficientNet-Lite0 network from the ImageNet weights its PyPI package ships (no
# download). It measured best of the recipes on the photographic bench (the README's
# "Which recipe makes the best map"). ``ml.models.BACKBONES`` holds the other choices;
# "random" init and SimCLR encoders stay available for any backbone.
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
# cores. The README's "Which recipe makes the best map" gives bench/recipes.py's
# figures for it and its alternatives, and what is still open.
SEAFEATS_EPOCHS = 10
SEAFEATS_INIT = DEFAULT_INIT
SEAFEATS_PATCH_SIZE = 64
SEAFEATS_LR = 1e-4
SEAFEATS_BATCH_SIZE = 3
SEAFEATS_LABEL_FEATURES = "patch"
# Rounds of template refinement per epoch (0: the paper's templates, the mean of all
# cells of each image-level class; see ml.losses.refine_pseudo_labels; it stops early
# once no cell changes). On the photographic bench it lifted the default recipe from
# 96.3 +- 1.3 to 97.8 +- 0.5 F1 (3 seeds; the supervised bound 99.2). Where it lost
# (the procedural bench, a 16-image sparse survey), a model trained on the true cells
# did no better than the paper's rule either (the README's "Which recipe makes the
# best map").
SEAFEATS_REFINE_ROUNDS = 20
# How SeaFeats encodes cells for its templates: each cell alone, or pooled from the
# whole-image pass (the paper's way).
LABEL_FEATURES: tuple[str, ...] = ("whole", "patch")
