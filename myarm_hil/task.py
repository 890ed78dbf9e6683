"""The pick-and-place task's steps: one table, read by the scene file's loader, the scene's
poses, the planner and the loop.

Each step is a motion named after the waypoint it ends at. ``phase`` is the task state (the FSM's
motion state, by value) that plays it; ``held``: the cube travels in the gripper; ``in_channel``:
the tool may be inside the hole's channel, and its path must stay on the channel's line;
``joint_space``: a joint-space path rather than an SE(3) screw motion (the start may be singular,
and home must come back on the same IK branch).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Step:
    name: str
    phase: str
    held: bool = False
    in_channel: bool = False
    joint_space: bool = False


STEPS: tuple[Step, ...] = (
    Step("home", "approach", joint_space=True),
    Step("hover", "approach"),
    Step("pregrasp", "approach"),
    Step("grasp", "approach"),
    Step("lift", "transport", held=True),
    Step("depart", "transport", held=True),
    Step("semi_final", "transport", held=True),
    Step("place", "insert", held=True, in_channel=True),
    Step("retreat", "retreat", in_channel=True),
    Step("return", "return", joint_space=True),
)
STEP_NAMES: tuple[str, ...] = tuple(s.name for s in STEPS)
# The poses the planner solves by IK: every step's end except home (given by the robot file).
WAYPOINTS: tuple[str, ...] = tuple(s.name for s in STEPS if s.name not in ("home", "return"))
PHASES: tuple[str, ...] = tuple(dict.fromkeys(s.phase for s in STEPS))
_BY_NAME = {s.name: s for s in STEPS}


def step(name: str) -> Step:
    """The step called ``name`` (KeyError for a name not in :data:`STEPS`)."""
    return _BY_NAME[name]


def steps_of(phase: str) -> tuple[str, ...]:
    """The steps ``phase`` plays, in order."""
    return tuple(s.name for s in STEPS if s.phase == phase)
