<!--
  quadstep quadruped: a torso with four legs, three joints per leg (the paper, section 2).

  Frame: z up, the creature faces +x.  Legs: FL front-left, FR front-right,
  HL hind-left, HR hind-right.  Leg A sticks out sideways from the torso, leg B
  hangs down from leg A's end, with a foot sphere at its tip.

  Joints (the paper's PhysX y-up axes mapped to MuJoCo's z-up):
    j1  torso -> leg A, about the vertical axis (swings the leg forward/back), +-50 deg
    j2  torso -> leg A, about the axis of travel (lifts leg A),               +-60 deg
    j3  leg A -> leg B, about the axis of travel (bends leg B),               +-60 deg
  Signs are mirrored per side so that "+" means the same motion on every leg:
    j1 +  swings the foot forward (+x);
    j2 +  lifts leg A (its tip goes up);
    j3 +  swings the foot inward, so that j2 = j3 = theta keeps leg B vertical
          while leg A is lifted (eq 5 drives j2 and j3 with one target).

  Dimensions, masses and servo gains are ours (the paper gives none); they follow
  what a prototype found stable: a heavy, flat torso and light legs, soft servos.
  Leg B's length (joint 3 to the foot centre) is read from this file by
  quadstep.world, which sizes the step from it.
-->
<mujoco model="quadstep_quadruped">
  <compiler angle="degree" autolimits="true"/>

  <default>
    <default class="leg">
      <joint type="hinge" damping="1" armature="0.01" limited="true"/>
      <geom type="capsule" size="0.015" mass="0.1" contype="0" conaffinity="0"
            rgba="0.85 0.55 0.2 1"/>
      <position kp="20" forcerange="-5 5" inheritrange="1"/>
      <default class="j1"><joint range="-50 50"/></default>
      <default class="j23"><joint range="-60 60"/></default>
      <default class="foot">
        <geom type="sphere" size="0.02" mass="0.01" rgba="0.2 0.2 0.2 1"
              friction="1.0 0.005 0.0001" condim="3"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="torso" pos="0 0 0.225">
      <freejoint name="root"/>
      <camera name="track" mode="trackcom" pos="-0.6 -1.2 0.7" xyaxes="0.89 -0.45 0 0.2 0.4 0.89"/>
      <geom name="torso" type="box" size="0.2 0.1 0.025" mass="5" contype="0" conaffinity="0"
            rgba="0.25 0.45 0.75 1"/>
      <geom name="head" type="box" size="0.02 0.06 0.015" pos="0.21 0 0.01" mass="0.001"
            contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/>
      <site name="torso" pos="0 0 0" size="0.01"/>

      <!-- front-left -->
      <body name="FL_legA" pos="0.18 0.1 0">
        <joint name="FL_j1" class="j1" axis="0 0 -1"/>
        <joint name="FL_j2" class="j23" axis="1 0 0"/>
        <geom name="FL_legA" class="leg" fromto="0 0 0 0 0.15 0"/>
        <body name="FL_legB" pos="0 0.15 0">
          <joint name="FL_j3" class="j23" axis="-1 0 0"/>
          <geom name="FL_legB" class="leg" fromto="0 0 0 0 0 -0.2"/>
          <geom name="FL_foot" class="foot" pos="0 0 -0.2"/>
          <site name="FL_foot" pos="0 0 -0.2" size="0.005"/>
        </body>
      </body>
      <!-- front-right -->
      <body name="FR_legA" pos="0.18 -0.1 0">
        <joint name="FR_j1" class="j1" axis="0 0 1"/>
        <joint name="FR_j2" class="j23" axis="-1 0 0"/>
        <geom name="FR_legA" class="leg" fromto="0 0 0 0 -0.15 0"/>
        <body name="FR_legB" pos="0 -0.15 0">
          <joint name="FR_j3" class="j23" axis="1 0 0"/>
          <geom name="FR_legB" class="leg" fromto="0 0 0 0 0 -0.2"/>
          <geom name="FR_foot" class="foot" pos="0 0 -0.2"/>
          <site name="FR_foot" pos="0 0 -0.2" size="0.005"/>
        </body>
      </body>
      <!-- hind-left -->
      <body name="HL_legA" pos="-0.18 0.1 0">
        <joint name="HL_j1" class="j1" axis="0 0 -1"/>
        <joint name="HL_j2" class="j23" axis="1 0 0"/>
        <geom name="HL_legA" class="leg" fromto="0 0 0 0 0.15 0"/>
        <body name="HL_legB" pos="0 0.15 0">
          <joint name="HL_j3" class="j23" axis="-1 0 0"/>
          <geom name="HL_legB" class="leg" fromto="0 0 0 0 0 -0.2"/>
          <geom name="HL_foot" class="foot" pos="0 0 -0.2"/>
          <site name="HL_foot" pos="0 0 -0.2" size="0.005"/>
        </body>
      </body>
      <!-- hind-right -->
      <body name="HR_legA" pos="-0.18 -0.1 0">
        <joint name="HR_j1" class="j1" axis="0 0 1"/>
        <joint name="HR_j2" class="j23" axis="-1 0 0"/>
        <geom name="HR_legA" class="leg" fromto="0 0 0 0 -0.15 0"/>
        <body name="HR_legB" pos="0 -0.15 0">
          <joint name="HR_j3" class="j23" axis="1 0 0"/>
          <geom name="HR_legB" class="leg" fromto="0 0 0 0 0 -0.2"/>
          <geom name="HR_foot" class="foot" pos="0 0 -0.2"/>
          <site name="HR_foot" pos="0 0 -0.2" size="0.005"/>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- One position servo per joint, following the target angle (ctrl in radians). -->
  <actuator>
    <position name="FL_j1" joint="FL_j1" class="j1"/>
    <position name="FL_j2" joint="FL_j2" class="j23"/>
    <position name="FL_j3" joint="FL_j3" class="j23"/>
    <position name="FR_j1" joint="FR_j1" class="j1"/>
    <position name="FR_j2" joint="FR_j2" class="j23"/>
    <position name="FR_j3" joint="FR_j3" class="j23"/>
    <position name="HL_j1" joint="HL_j1" class="j1"/>
    <position name="HL_j2" joint="HL_j2" class="j23"/>
    <position name="HL_j3" joint="HL_j3" class="j23"/>
    <position name="HR_j1" joint="HR_j1" class="j1"/>
    <position name="HR_j2" joint="HR_j2" class="j23"/>
    <position name="HR_j3" joint="HR_j3" class="j23"/>
  </actuator>
</mujoco>
