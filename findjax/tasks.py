"""FIND's task vocabulary: the eight tasks in four reversible pairs (the paper's instructions verbatim), their
episode time limits, and the scene-recovery (intervention) categories of the paper's Table 1."""
from __future__ import annotations

from typing import NamedTuple


class Task(NamedTuple):
    id: int
    name: str
    instruction: str
    inverse: int


TASKS: tuple[Task, ...] = (
    Task(0, "cube_into_bowl", "Put a cube into the bowl", 1),
    Task(1, "cube_out_of_bowl", "Take the cube out of the bowl", 0),
    Task(2, "stack", "Stack one cube on the other cube", 3),
    Task(3, "unstack", "Take the top cube off the other cube", 2),
    Task(4, "open_drawer", "Open the drawer", 5),
    Task(5, "close_drawer", "Close the drawer", 4),
    Task(6, "hang_mug", "Hang the mug on the mug tree", 7),
    Task(7, "unhang_mug", "Take the mug off the mug tree", 6),
)
NUM_TASKS = len(TASKS)
NAMES = tuple(t.name for t in TASKS)
INSTRUCTIONS = tuple(t.instruction for t in TASKS)
INVERSE = tuple(t.inverse for t in TASKS)
BY_NAME = {t.name: t for t in TASKS}
BY_INSTRUCTION = {t.instruction: t for t in TASKS}

# per-task episode time limits in control steps of 20 ms: cube tasks 6 s, drawer 4 s, mug 8 s
TIME_LIMIT: tuple[int, ...] = (300, 300, 300, 300, 200, 200, 400, 400)

# scene-recovery categories, in the order of the paper's Table 1; the last has no real-robot counterpart
CATEGORIES: tuple[str, ...] = (
    "object dropped in unfavourable pose",
    "difficult-to-separate objects",
    "object outside reachable workspace",
    "unstable physics (simulation only)",
)
ROBOT_CATEGORIES = CATEGORIES[:3]
UNSTABLE_PHYSICS = 3

assert len(TIME_LIMIT) == len(TASKS)
assert all(TASKS[t.inverse].inverse == t.id for t in TASKS), "inverse pairs must be symmetric"
assert all(t.id == i for i, t in enumerate(TASKS))


def task_id(name_or_instruction: str) -> int:
    """Task index from its short name or its instruction; raises ValueError naming the unknown task."""
    if name_or_instruction in BY_NAME:
        return BY_NAME[name_or_instruction].id
    if name_or_instruction in BY_INSTRUCTION:
        return BY_INSTRUCTION[name_or_instruction].id
    raise ValueError(f"unknown task {name_or_instruction!r}; known: {', '.join(NAMES)}")
