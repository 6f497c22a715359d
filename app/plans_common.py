"""Plan helpers shared by the route modules (kept out of ``app/api/routes/`` so that no route
module imports another one)."""

from __future__ import annotations

from typing import Any

from app.models import Plan, PlanPublic, Segment

__all__ = ["plan_duration_s", "plan_public"]


def plan_duration_s(segments: list[dict[str, Any]] | list[Segment], repetitions: int) -> float:
    """Total plan duration, s (repetitions × Σ segment durations)."""
    total = 0.0
    for seg in segments:
        s = seg if isinstance(seg, Segment) else Segment.model_validate(seg)
        total += s.duration_s
    return total * repetitions


def plan_public(plan: Plan) -> PlanPublic:
    """API view of a stored plan."""
    return PlanPublic.model_validate(
        {
            "id": plan.id,
            "name": plan.name,
            "segments": plan.segments,
            "repetitions": plan.repetitions,
            "contact": plan.contact,
            "notes": plan.notes,
            "version": plan.version,
            "owner_id": plan.owner_id,
            "duration_s": plan_duration_s(plan.segments, plan.repetitions),
            "created_at": plan.created_at,
            "updated_at": plan.updated_at,
            "archived_at": plan.archived_at,
        }
    )
