"""Plan helpers shared by the route modules (kept out of ``app/api/routes/`` so that no route
module imports another one)."""

from __future__ import annotations

from typing import Any

from app.models import Segment

__all__ = ["plan_duration_s"]


def plan_duration_s(segments: list[dict[str, Any]] | list[Segment], repetitions: int) -> float:
    """Total plan duration, s (repetitions × Σ segment durations)."""
    total = 0.0
    for seg in segments:
        s = seg if isinstance(seg, Segment) else Segment.model_validate(seg)
        total += s.duration_s
    return total * repetitions
