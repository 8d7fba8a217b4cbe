"""The motor command of a grasp, as data: what each tendon is asked to do.

A demonstration records one (`rpgrip.planner.demonstration`), a grasp model
keeps one per grasp, and `TendonDrive.command` / `Gripper.grasp` carry it out.
It knows nothing of the servos that execute it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class MotorCommand:
    """What a grasp asks of each tendon (by finger): wind to a travel (m), pulling
    with at most so much current (A)."""

    travel_m: Mapping[int, float]
    current_a: Mapping[int, float]


__all__ = ["MotorCommand"]
