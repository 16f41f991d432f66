"""The tiny CLIP checkpoint of the worker tests, for the end-to-end loop."""

from __future__ import annotations

from tests.worker.conftest import tiny_clip

__all__ = ["tiny_clip"]
