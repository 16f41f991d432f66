"""The model weights an installation can fetch, with where they come from and their checksums."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from torchvision.models import ResNet18_Weights


class WeightKind(enum.StrEnum):
    clip = "clip"
    resnet18 = "resnet18"


@dataclass(frozen=True)
class WeightSpec:
    """One downloadable weights file.

    ``sha256`` is the whole digest where the publisher gives it; torchvision publishes
    only the first hex digits, in the file name (``resnet18-f37072fd.pth``), and
    ``torch.hub`` checks exactly that prefix, so ``sha256`` may be a prefix.
    """

    kind: WeightKind
    title: str
    filename: str
    url: str
    sha256: str
    size: int | None
    # For CLIP: the open_clip architecture these weights load into.
    clip_model: str = ""


def _torchvision_prefix(filename: str) -> str:
    # "resnet18-f37072fd.pth" -> "f37072fd"
    return filename.rsplit("-", 1)[-1].split(".", 1)[0]


_RESNET18_URL = ResNet18_Weights.IMAGENET1K_V1.url
_RESNET18_FILE = _RESNET18_URL.rsplit("/", 1)[-1]

CATALOG: dict[WeightKind, WeightSpec] = {
    WeightKind.clip: WeightSpec(
        kind=WeightKind.clip,
        title="CLIP ViT-B/32 (OpenAI)",
        filename="ViT-B-32.pt",
        url=(
            "https://openaipublic.azureedge.net/clip/models/"
            "40d365715913c9da98579312b702a82c18be219cc2a73407c4526f58eba950af/ViT-B-32.pt"
        ),
        sha256="40d365715913c9da98579312b702a82c18be219cc2a73407c4526f58eba950af",
        size=353_976_522,
        # OpenAI's weights were trained with QuickGELU activations.
        clip_model="ViT-B-32-quickgelu",
    ),
    WeightKind.resnet18: WeightSpec(
        kind=WeightKind.resnet18,
        title="ResNet-18 ImageNet (torchvision IMAGENET1K_V1)",
        filename=_RESNET18_FILE,
        url=_RESNET18_URL,
        sha256=_torchvision_prefix(_RESNET18_FILE),
        size=None,
    ),
}


def spec_for(kind: WeightKind, mirror: str = "") -> WeightSpec:
    """The catalog entry, fetched from ``mirror`` (a base URL holding the same file names)
    instead of the publisher when one is set."""
    spec = CATALOG[kind]
    if not mirror.strip():
        return spec
    base = mirror.strip().rstrip("/")
    return WeightSpec(**{**spec.__dict__, "url": f"{base}/{spec.filename}"})
