"""The pick-and-place task's steps: one table, read by the scene file's loader, the scene's
poses, the planner, the FSM and the loop.

Each step is a motion named after the waypoint it ends at. ``phase`` is the task state (the FSM's
motion state, by value) that plays it; ``held``: the cube travels in the gripper; ``in_channel``:
the tool may be inside the hole's channel, and its path must stay on the channel's line;
``joint_space``: a joint-space path to the robot file's home configuration rather than an SE(3)
screw motion to a solved waypoint (the start may be singular, and home must come back on the
same IK branch); ``by_hole``: the waypoint is set from the hole, not from the cube where it lies
(it depends on the cube's turn at the place and on the insertion depth); ``seed``: the waypoint
whose IK solution the planner starts this one's from ("": the step before).
"""

from __future__ import annotations

from dataclasses import dataclass

# Gripper openings [0 closed … 1 open]: the grasp closes fully on the cube, the release opens fully.
GRIPPER_CLOSED = 0.0
GRIPPER_OPEN = 1.0


@dataclass(frozen=True)
class Step:
    name: str
    phase: str
    held: bool = False
    in_channel: bool = False
    joint_space: bool = False
    by_hole: bool = False
    seed: str = ""


STEPS: tuple[Step, ...] = (
    Step("home", "approach", joint_space=True),
    Step("hover", "approach"),
    Step("pregrasp", "approach"),
    Step("grasp", "approach"),
    Step("lift", "transport", held=True),
    # The place is the tightest pose: solved first from the lift, the insertion's ends from it
    # (one IK branch for the whole insertion).
    Step("depart", "transport", held=True, by_hole=True, seed="semi_final"),
    Step("semi_final", "transport", held=True, by_hole=True, seed="place"),
    Step("place", "insert", held=True, in_channel=True, by_hole=True, seed="lift"),
    Step("retreat", "retreat", in_channel=True, by_hole=True),
    Step("return", "return", joint_space=True),
)
STEP_NAMES: tuple[str, ...] = tuple(s.name for s in STEPS)
# The poses the planner solves by IK: every step's end but home's (given by the robot file).
WAYPOINTS: tuple[str, ...] = tuple(s.name for s in STEPS if not s.joint_space)
PHASES: tuple[str, ...] = tuple(dict.fromkeys(s.phase for s in STEPS))
_BY_NAME = {s.name: s for s in STEPS}


def step(name: str) -> Step:
    """The step called ``name`` (KeyError for a name not in :data:`STEPS`)."""
    return _BY_NAME[name]


def steps_of(phase: str) -> tuple[str, ...]:
    """The steps ``phase`` plays, in order."""
    return tuple(s.name for s in STEPS if s.phase == phase)


def seed_of(name: str) -> str:
    """The step whose IK solution seeds ``name``'s: its ``seed``, else the step before it."""
    s = step(name)
    return s.seed or STEP_NAMES[STEP_NAMES.index(name) - 1]
