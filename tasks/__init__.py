"""bevmtl tasks: one module per task (head + targets + losses + metrics + decode).

Tasks measure with torchmetrics, which ``import bevmtl.tasks`` must not load (deployment code
imports only ``bevmtl.heads``; tests/test_packaging.py checks this), so the task classes are
exported lazily: ``from bevmtl.tasks import MotionSegTask`` imports ``bevmtl.tasks.motion`` on
first use.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .detection import KeypointDetectionTask
    from .motion import MotionSegTask

__all__ = ["KeypointDetectionTask", "MotionSegTask"]

_LAZY = {"KeypointDetectionTask": ".detection", "MotionSegTask": ".motion"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
