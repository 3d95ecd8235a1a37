"""The scene-state vector z: one documented layout, read by feasibility, the judge, the learner's features
(``features.py``) and the robot path.

z is a float32 vector of length ``Z_SIZE`` per workspace. Poses are in the world frame (metres, quaternions
w-x-y-z). Relation flags are 0.0 / 1.0 floats computed by ``findjax.sim.workspace.Workspace.scene_state`` with the thresholds
in ``findjax.sim.workspace.Thresholds``; feasibility and the oracle judge combine these flags, never raw geometry,
so a real-robot perception module only has to fill the same vector.

| index  | name              | meaning |
|--------|-------------------|---------|
| 0:3    | cube_a_pos        | red cube centre |
| 3:7    | cube_a_quat       | red cube orientation |
| 7:10   | cube_b_pos        | blue cube centre |
| 10:14  | cube_b_quat       | blue cube orientation |
| 14:17  | mug_pos           | mug body centre |
| 17:21  | mug_quat          | mug orientation |
| 21     | drawer_opening    | drawer slide position, metres (0 = closed) |
| 22     | gripper_opening   | distance between the fingers, metres (0 = closed, 0.08 = open) |
| 23:26  | ee_pos            | gripper site (between the fingertips) |
| 26     | a_in_bowl         | red cube rests inside the bowl |
| 27     | b_in_bowl         | blue cube rests inside the bowl |
| 28     | a_on_b            | red cube rests on top of the blue cube |
| 29     | b_on_a            | blue cube rests on top of the red cube |
| 30     | mug_on_tree       | mug hangs on the tree branch by its handle |
| 31     | mug_upright       | mug axis within the upright tolerance |
| 32     | a_reachable       | red cube inside the reachable box |
| 33     | b_reachable       | blue cube inside the reachable box |
| 34     | mug_reachable     | mug inside the reachable box |
| 35     | a_on_table        | red cube rests on the table top, outside bowl |
| 36     | b_on_table        | blue cube rests on the table top, outside bowl |
| 37     | mug_on_table      | mug stands upright on the table top |
| 38     | drawer_open       | drawer opening >= open threshold |
| 39     | drawer_closed     | drawer opening <= closed threshold |
| 40     | a_flat            | red cube rests on a face (any face down, within tilt tolerance) |
| 41     | b_flat            | blue cube rests on a face |
| 42     | a_on_cabinet      | red cube rests on the cabinet top |
| 43     | b_on_cabinet      | blue cube rests on the cabinet top |
| 44     | a_grasped         | red cube between the fingers, gripper closed on it |
| 45     | b_grasped         | blue cube between the fingers |
| 46     | mug_grasped       | mug between the fingers |
| 47     | a_off_table       | red cube fell off the table (z below the table top) |
| 48     | b_off_table       | blue cube fell off the table |
| 49     | mug_off_table     | mug fell off the table |
| 50     | a_at_rest         | red cube speed below the rest threshold |
| 51     | b_at_rest         | blue cube speed below the rest threshold |
| 52     | mug_at_rest       | mug speed below the rest threshold |
"""
from __future__ import annotations

CUBE_A_POS = slice(0, 3)
CUBE_A_QUAT = slice(3, 7)
CUBE_B_POS = slice(7, 10)
CUBE_B_QUAT = slice(10, 14)
MUG_POS = slice(14, 17)
MUG_QUAT = slice(17, 21)
DRAWER_OPENING = 21
GRIPPER_OPENING = 22
EE_POS = slice(23, 26)

# the drawer's reach (world frame, metres): the cabinet's footprint extended towards the robot (-x) by the drawer's
# travel, its front and handle, widened by a cube's half size; only a cube whose centre lies in this box can be in
# the drawer's way (feasibility's ``lodged``)
DRAWER_REACH_LO = (0.29, 0.135, -0.05)
DRAWER_REACH_HI = (0.80, 0.405, 0.20)

FLAG_NAMES = (
    "a_in_bowl", "b_in_bowl", "a_on_b", "b_on_a", "mug_on_tree", "mug_upright",
    "a_reachable", "b_reachable", "mug_reachable", "a_on_table", "b_on_table", "mug_on_table",
    "drawer_open", "drawer_closed", "a_flat", "b_flat", "a_on_cabinet", "b_on_cabinet",
    "a_grasped", "b_grasped", "mug_grasped", "a_off_table", "b_off_table", "mug_off_table",
    "a_at_rest", "b_at_rest", "mug_at_rest",
)
FLAG0 = 26
FLAG = {name: FLAG0 + i for i, name in enumerate(FLAG_NAMES)}
Z_SIZE = FLAG0 + len(FLAG_NAMES)

# the named indices as module constants, so code reads ``L.A_IN_BOWL``
globals().update({name.upper(): idx for name, idx in FLAG.items()})

NAMES = (
    [f"cube_a_pos_{c}" for c in "xyz"] + [f"cube_a_quat_{c}" for c in "wxyz"]
    + [f"cube_b_pos_{c}" for c in "xyz"] + [f"cube_b_quat_{c}" for c in "wxyz"]
    + [f"mug_pos_{c}" for c in "xyz"] + [f"mug_quat_{c}" for c in "wxyz"]
    + ["drawer_opening", "gripper_opening"] + [f"ee_pos_{c}" for c in "xyz"] + list(FLAG_NAMES)
)
assert len(NAMES) == Z_SIZE
