<!--
  quadstep world: flat floor, a step across the path, the goal on top of it.

  The creature starts at the origin facing +x; the step's front face is at
  x = step_x; the step is a platform (the paper's "段差", a change of level), so
  the goal at x = goal_x lies on its top.  quadstep.world sets the step's height
  (a fraction of leg B's length: the paper's one quarter) and moves the step and
  the goal from the config; the numbers below are only the defaults it overwrites.

  Only the feet collide, and only with the floor and the step (explicit pairs):
  with the torso kept above 0.19 m and the step 0.05 m high, no other pair
  can touch before the body has fallen, and every pruned pair makes MJX faster.
-->
<mujoco model="quadstep">
  <include file="quadruped.xml"/>

  <option timestep="0.01" iterations="1" ls_iterations="4">
    <flag eulerdamp="disable"/>
  </option>

  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
    <rgba haze="0.78 0.84 0.9 1"/>
    <global offwidth="1280" offheight="720"/>
    <!-- 2048: shadows look the same as 4096 up to 720p and render a third faster on CPUs -->
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <!-- looks only (videos): a sky, a floor that does not glare, a step that stands out -->
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.88" rgb2="0.95 0.97 1"
             width="512" height="3072"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.72 0.74 0.77" rgb2="0.6 0.63 0.67"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0"/>
    <material name="step" rgba="0.55 0.5 0.45 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="1 -1 4" dir="-0.2 0.2 -1" directional="true" castshadow="true"
           diffuse="0.7 0.7 0.7"/>
    <geom name="floor" type="plane" size="6 6 0.1" material="grid" contype="0" conaffinity="0"/>
    <!-- size and pos are set by quadstep.world: height = step_height_ratio * leg B -->
    <geom name="step" type="box" size="1.5 1.5 0.025" pos="2.1 0 0.025" material="step"
          contype="0" conaffinity="0"/>
    <site name="step_edge" pos="0.6 0 0" size="0.01" rgba="1 1 1 0"/>
    <site name="goal" pos="1.2 0 0.05" size="0.25" type="cylinder" rgba="0.5 0.5 0.5 0.8"/>
    <camera name="top" pos="0.8 0 4" xyaxes="1 0 0 0 1 0"/>
  </worldbody>

  <contact>
    <pair geom1="FL_foot" geom2="floor"/>
    <pair geom1="FR_foot" geom2="floor"/>
    <pair geom1="HL_foot" geom2="floor"/>
    <pair geom1="HR_foot" geom2="floor"/>
    <pair geom1="FL_foot" geom2="step"/>
    <pair geom1="FR_foot" geom2="step"/>
    <pair geom1="HL_foot" geom2="step"/>
    <pair geom1="HR_foot" geom2="step"/>
  </contact>

  <sensor>
    <!-- ANN inputs (eq 6 section 3.2): the goal and the step seen from the torso -->
    <framepos name="goal_in_torso" objtype="site" objname="goal" reftype="site" refname="torso"/>
    <framepos name="torso_from_step" objtype="site" objname="torso" reftype="site" refname="step_edge"/>
    <jointpos name="FL_j1" joint="FL_j1"/>
    <jointpos name="FR_j1" joint="FR_j1"/>
    <jointpos name="HL_j1" joint="HL_j1"/>
    <jointpos name="HR_j1" joint="HR_j1"/>
    <!-- the body's tilt: the torso's up axis in the world frame -->
    <framezaxis name="torso_up" objtype="site" objname="torso"/>
    <!-- pose for fitness and analysis -->
    <framepos name="torso_pos" objtype="site" objname="torso"/>
    <framexaxis name="torso_heading" objtype="site" objname="torso"/>
  </sensor>
</mujoco>
