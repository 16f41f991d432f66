"""Zero-shot CLIP as a supervisor: prompt sets, model loading and cell pseudo-labels.

open_clip is imported only when a model is loaded (it takes seconds to import).
"""

from ml.clip.loader import ClipError, ClipModel, ClipWeightsUnavailable, load_clip
from ml.clip.prompts import PromptError, PromptSet, default_prompts, load_prompts, save_prompts

__all__ = [
    "ClipError",
    "ClipModel",
    "ClipWeightsUnavailable",
    "PromptError",
    "PromptSet",
    "default_prompts",
    "load_clip",
    "load_prompts",
    "save_prompts",
]
