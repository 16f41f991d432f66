"""The one tiny open_clip model the tests build, saved as a local checkpoint.

Randomly initialised and very small, so the real pseudo-labelling path runs offline in
seconds (its labels are arbitrary). It goes through exactly the loading code real
weights use (``open_clip.create_model_and_transforms(name, pretrained=PATH)``); its
config is a JSON file, which ``load_clip`` (and ``SEAGRASS_CLIP_MODEL``) accepts as the
model name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

TINY_NAME = "seagrass-test-tiny-clip"
TINY_CONFIG = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "patch_size": 16, "head_width": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}


@dataclass(frozen=True)
class TinyClip:
    config: Path
    checkpoint: Path
    state: dict[str, torch.Tensor]


def build_tiny_clip(folder: Path, seed: int = 0) -> TinyClip:
    import open_clip

    folder.mkdir(parents=True, exist_ok=True)
    config = folder / f"{TINY_NAME}.json"
    config.write_text(json.dumps(TINY_CONFIG), encoding="utf-8")
    open_clip.add_model_config(config)
    torch.manual_seed(seed)
    model = open_clip.create_model(TINY_NAME)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    checkpoint = folder / "tiny-clip.pt"
    torch.save(state, checkpoint)
    return TinyClip(config=config, checkpoint=checkpoint, state=state)
