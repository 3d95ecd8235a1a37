<!--
  findjax's FIND workspace: a Panda on a table with two cubes, a bowl, a drawer cabinet, a mug and a mug tree.
  World frame: the robot base at the origin, x forward (away from the robot), z up, the table top at z = 0.

  Solver and step (chosen for speed on thousands of MJX copies, and stability of resting contacts):
  - timestep 5 ms with 4 physics substeps per 20 ms control step (50 Hz control): the same sim/control rates as
    MuJoCo Playground's Panda environments, so throughput compares like with like.
  - implicitfast integrator: implicit in the joint damping and actuator velocity terms, so stiff position servos
    and damped finger joints stay stable at 5 ms; cheaper than full implicit (no Coriolis derivatives).
  - Newton solver with 4 iterations and 4 line-search iterations: Newton converges in a few iterations on these
    small problems; more iterations bought no measurable drift reduction for resting stacks (see tests). The
    solver is two thirds of an MJX step on the GPU: 8 -> 4 line-search iterations ran 1.2x faster with the same
    unstable-physics count, 2 Newton iterations 1.4x faster with 24x as many (BENCHMARKS.md).
  - pyramidal friction cones (MJX's fast path), eulerdamp off (the implicitfast integrator already handles
    damping; the extra Euler damping solve costs time on GPU).

  Collision whitelist by contype / conaffinity bits (a pair collides when one side's contype meets the other's
  conaffinity). Every other pair is never computed, which is what makes the scene cheap in MJX:
      1 table top   2 cube   4 mug body   8 finger pad   16 bowl wall / cabinet   32 mug handle
      64 mug tree   128 drawer handle   256 palm
  cube      contype 2  conaffinity 1|2|4|16 = 23  -> table, other cube, mug, bowl walls, cabinet top
  mug body  contype 4  conaffinity 1|16|64 = 81   -> table, bowl walls, cabinet, tree
  handle    contype 32 conaffinity 1|64 = 65      -> table, tree (post and branch)
  pads      contype 8  conaffinity 1|2|4|128=135  -> table, cubes, mug body, drawer handle
  palm      contype 256 conaffinity 1             -> table
  Not computed (and why): arm links (no task needs them), pads vs mug handle / cabinet / bowl (the scripted
  motions keep clear; a learned residual can push through them, which the physics-sanity checks flag), cubes vs
  tree and drawer front (out of each other's reach in the layouts sampled).
  MJX caps (custom numerics, ignored by C MuJoCo): max_geom_pairs keeps, per collision function, only the
  nearest pairs by bounding sphere before the narrow phase; max_contact_points keeps the deepest contacts for
  the solver. Both are set well above what a resting or manipulated scene uses (tests compare against C MuJoCo).
-->
<mujoco model="findjax_workspace">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" iterations="4" ls_iterations="4" cone="pyramidal"
          solver="Newton" impratio="1">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="8M"/>
  <custom>
    <numeric name="max_geom_pairs" data="6"/>
    <numeric name="max_contact_points" data="40"/>
  </custom>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>

  <default>
    <default class="object">
      <geom condim="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="static">
      <geom condim="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001" contype="16" conaffinity="0"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.62 0.55 0.47" rgb2="0.58 0.51 0.43" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 6" reflectance="0.05"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.8 0.85" rgb2="0.3 0.35 0.4" width="64" height="64"/>
  </asset>

  <include file="panda.xml"/>

  <worldbody>
    <light name="key" pos="0.4 -0.6 1.6" dir="0 0.4 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <light name="fill" pos="1.2 0.8 1.2" dir="-0.6 -0.4 -0.7" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <camera name="third_person" pos="1.3 -0.9 1.05" xyaxes="0.692 0.722 0 -0.395 0.378 0.837" fovy="50"/>
    <!-- table top: a plane (cheapest collision); the table's footprint is x in [-0.2, 0.9], y in [-0.55, 0.55],
         and an object outside it counts as off the table (the scene state reports it) -->
    <geom name="table" type="plane" size="0.55 0.55 0.02" pos="0.35 0 0" material="table" contype="1" conaffinity="0"
          condim="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <geom name="table_body" type="box" size="0.55 0.55 0.02" pos="0.35 0 -0.021" rgba="0.45 0.38 0.3 1" contype="0" conaffinity="0"/>

    <!-- bowl: fixed square rim of four capsules held 2 cm above the table; a cube in it rests on the table
         inside the rim (inner half-width 0.075 m fits both 5 cm cubes side by side) -->
    <body name="bowl" pos="0.45 -0.22 0" childclass="static">
      <geom name="bowl_floor" type="box" size="0.087 0.087 0.001" pos="0 0 0.001" rgba="0.85 0.85 0.8 1" contype="0" conaffinity="0"/>
      <geom name="bowl_wall_px" type="capsule" size="0.012" fromto="0.087 -0.087 0.02 0.087 0.087 0.02" rgba="0.9 0.9 0.85 1"/>
      <geom name="bowl_wall_nx" type="capsule" size="0.012" fromto="-0.087 -0.087 0.02 -0.087 0.087 0.02" rgba="0.9 0.9 0.85 1"/>
      <geom name="bowl_wall_py" type="capsule" size="0.012" fromto="-0.087 0.087 0.02 0.087 0.087 0.02" rgba="0.9 0.9 0.85 1"/>
      <geom name="bowl_wall_ny" type="capsule" size="0.012" fromto="-0.087 -0.087 0.02 0.087 -0.087 0.02" rgba="0.9 0.9 0.85 1"/>
    </body>

    <!-- cabinet with one drawer: a box whose top holds objects; the drawer slides out towards the robot (-x)
         by up to 0.15 m; its handle is a horizontal bar 5.5 cm proud of the front, pinched from above -->
    <body name="cabinet" pos="0.66 0.27 0" childclass="static">
      <geom name="cabinet" type="box" size="0.12 0.11 0.07" pos="0 0 0.07" rgba="0.55 0.42 0.3 1"/>
      <body name="drawer" pos="-0.12 0 0">
        <inertial mass="0.8" pos="0.08 0 0.07" diaginertia="0.005 0.005 0.005"/>
        <!-- damping makes the drawer stay where it is left; the range gives the fully open position -->
        <joint name="drawer" type="slide" axis="-1 0 0" range="0 0.15" damping="20" armature="0.05"/>
        <geom name="drawer_front" type="box" size="0.01 0.1 0.055" pos="-0.005 0 0.07" rgba="0.62 0.48 0.34 1" contype="0" conaffinity="0" mass="0"/>
        <geom name="drawer_box" type="box" size="0.1 0.09 0.045" pos="0.1 0 0.065" rgba="0.5 0.38 0.27 1" contype="0" conaffinity="0" mass="0"/>
        <geom name="drawer_standoff_l" type="box" size="0.025 0.006 0.006" pos="-0.04 -0.04 0.075" rgba="0.7 0.7 0.72 1" contype="0" conaffinity="0" mass="0"/>
        <geom name="drawer_standoff_r" type="box" size="0.025 0.006 0.006" pos="-0.04 0.04 0.075" rgba="0.7 0.7 0.72 1" contype="0" conaffinity="0" mass="0"/>
        <geom name="drawer_handle" type="capsule" size="0.01" fromto="-0.065 -0.05 0.075 -0.065 0.05 0.075"
              rgba="0.75 0.75 0.78 1" contype="128" conaffinity="0" mass="0" condim="3" friction="1.5 0.005 0.0001"/>
        <site name="drawer_handle" pos="-0.065 0 0.075" size="0.005" group="4"/>
      </body>
    </body>

    <!-- mug tree: a post with one branch rising 17 deg towards the robot and an upturned tip; the mug hangs by
         its handle on the branch -->
    <body name="mug_tree" pos="0.64 -0.02 0" childclass="static">
      <geom name="tree_base" type="box" size="0.05 0.05 0.008" pos="0 0 0.008" rgba="0.4 0.3 0.22 1" contype="0" conaffinity="0"/>
      <geom name="tree_post" type="capsule" size="0.012" fromto="0 0 0.0 0 0 0.32" rgba="0.45 0.33 0.24 1" contype="64"/>
      <geom name="tree_branch" type="capsule" size="0.008" fromto="-0.01 0 0.22 -0.11 0 0.25" rgba="0.45 0.33 0.24 1" contype="64"/>
      <geom name="tree_tip" type="capsule" size="0.008" fromto="-0.11 0 0.25 -0.113 0 0.265" rgba="0.45 0.33 0.24 1" contype="64"/>
      <site name="branch_tip" pos="-0.11 0 0.25" size="0.005" group="4"/>
      <site name="branch_mid" pos="-0.07 0 0.238" size="0.005" group="4"/>
    </body>

    <!-- objects: 5 cm cubes of 100 g and a 6 x 6 x 9 cm mug of 150 g with a handle loop on its +y side
         (the loop's opening faces along x, so the branch threads through it when the mug moves along x) -->
    <body name="cube_a" pos="0.4 0.05 0.025">
      <freejoint name="cube_a"/>
      <geom name="cube_a" class="object" type="box" size="0.025 0.025 0.025" mass="0.1" rgba="0.85 0.15 0.12 1"
            contype="2" conaffinity="23"/>
    </body>
    <body name="cube_b" pos="0.4 -0.05 0.025">
      <freejoint name="cube_b"/>
      <geom name="cube_b" class="object" type="box" size="0.025 0.025 0.025" mass="0.1" rgba="0.12 0.3 0.85 1"
            contype="2" conaffinity="23"/>
    </body>
    <body name="mug" pos="0.4 0.15 0.045">
      <!-- a little damping on the mug (all six dofs): a hanging mug stops swinging within a second, as a real
           mug on a tree does through friction at its handle; negligible for its free flight (tau = 30 s) -->
      <joint name="mug" type="free" damping="0.005"/>
      <geom name="mug" class="object" type="box" size="0.03 0.03 0.045" mass="0.15" rgba="0.95 0.8 0.2 1"
            contype="4" conaffinity="81"/>
      <geom name="mug_handle_top" class="object" type="capsule" size="0.006" fromto="0 0.03 0.035 0 0.062 0.035"
            mass="0.01" rgba="0.95 0.8 0.2 1" contype="32" conaffinity="65"/>
      <geom name="mug_handle_out" class="object" type="capsule" size="0.006" fromto="0 0.062 0.035 0 0.062 -0.03"
            mass="0.01" rgba="0.95 0.8 0.2 1" contype="32" conaffinity="65"/>
      <geom name="mug_handle_bot" class="object" type="capsule" size="0.006" fromto="0 0.062 -0.03 0 0.03 -0.03"
            mass="0.01" rgba="0.95 0.8 0.2 1" contype="32" conaffinity="65"/>
      <site name="mug_handle" pos="0 0.046 0.0025" size="0.004" group="4"/>
    </body>
  </worldbody>

  <keyframe>
    <!-- home: arm above the table, gripper pointing down and open; objects in a default layout -->
    <key name="home"
         qpos="0 -0.3 0 -2.2 0 1.9 0.785398 0.04 0.04  0  0.4 0.05 0.025 1 0 0 0  0.4 -0.05 0.025 1 0 0 0  0.38 0.17 0.045 1 0 0 0"
         ctrl="0 -0.3 0 -2.2 0 1.9 0.785398 0.04"/>
  </keyframe>
</mujoco>
