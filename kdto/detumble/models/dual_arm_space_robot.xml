<!--
  Free-floating dual-arm space robot holding a tumbling target.

  Yan, Yuan, Xu, Hu, Liang, "Kinodynamic Trajectory Optimization of Dual-Arm
  Space Robot for Stabilizing a Tumbling Target": Table 2 (mass properties) and
  Section 4 (two central-symmetric 7-DOF S-R-S arms, initial configuration
  left (0, 45, 0, 90, 0, 45, 0) deg, right (0, -45, 0, -90, 0, -45, 0) deg).

  This file is the single description of the robot: kdto.detumble.models.load builds the
  JAX kinematics from it and kdto.detumble.sim runs it in MuJoCo / MJX.

  Frames.  The base frame Sigma_0 is the base body frame; its origin is the base
  CoM.  Each arm's mount frame has z_m along the arm at zero joint angles.
  Left mount: (0, +0.3, 0), x_m = +x, y_m = -z, z_m = +y (a -90 deg turn about x).
  Right mount: the left one turned 180 deg about the base x axis: (0, -0.3, 0),
  x_m = +x, y_m = +z, z_m = -y (a +90 deg turn about x).
  Joints 1, 3, 5, 7 turn about local z, joints 2, 4, 6 about local x; adjacent
  axes intersect (no offsets).  Lengths along local z: mount-shoulder 0.1 m,
  shoulder-elbow and elbow-wrist 0.4/sqrt(2) = 0.28284271247461906 m, wrist-tool
  tip 0.2 m.  Collisions are off; gravity is zero.
-->
<mujoco model="dual_arm_space_robot">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option gravity="0 0 0" timestep="0.002" integrator="RK4">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint type="hinge" damping="0" armature="0"/>
    <motor ctrllimited="false"/>
    <default class="link">
      <geom type="capsule" size="0.03" rgba="0.75 0.75 0.8 1"/>
    </default>
  </default>

  <visual>
    <global offwidth="800" offheight="600"/>
  </visual>

  <worldbody>
    <light pos="0 -1.5 2.5" dir="0 0.5 -1" directional="true"/>
    <camera name="overview" pos="1.9 -1.3 1.25" xyaxes="0.56 0.83 0 -0.38 0.26 0.89"/>

    <body name="base" pos="0 0 0">
      <freejoint name="base_free"/>
      <inertial pos="0 0 0" mass="500" diaginertia="50 50 50"/>
      <geom name="base_box" type="box" size="0.25 0.4 0.25" pos="0 0 -0.25" rgba="0.85 0.7 0.3 1"/>

      <!-- Left arm -->
      <body name="left_link1" pos="0 0.3 0" quat="0.7071067811865476 -0.7071067811865476 0 0">
        <joint name="left_j1" axis="0 0 1"/>
        <inertial pos="0 0 0.05" mass="4" diaginertia="0.012 0.012 0.002"/>
        <geom class="link" fromto="0 0 0 0 0 0.1"/>
        <body name="left_link2" pos="0 0 0.1">
          <joint name="left_j2" axis="1 0 0"/>
          <inertial pos="0 0 0" mass="2" diaginertia="0.003 0.003 0.0008"/>
          <geom class="link" type="sphere" size="0.04"/>
          <body name="left_link3" pos="0 0 0">
            <joint name="left_j3" axis="0 0 1"/>
            <inertial pos="0 0 0.14142135623730953" mass="6" diaginertia="0.052 0.052 0.006"/>
            <geom class="link" fromto="0 0 0 0 0 0.28284271247461906"/>
            <body name="left_link4" pos="0 0 0.28284271247461906">
              <joint name="left_j4" axis="1 0 0"/>
              <inertial pos="0 0 0" mass="2" diaginertia="0.003 0.003 0.0008"/>
              <geom class="link" type="sphere" size="0.04"/>
              <body name="left_link5" pos="0 0 0">
                <joint name="left_j5" axis="0 0 1"/>
                <inertial pos="0 0 0.14142135623730953" mass="6" diaginertia="0.052 0.052 0.006"/>
                <geom class="link" fromto="0 0 0 0 0 0.28284271247461906"/>
                <body name="left_link6" pos="0 0 0.28284271247461906">
                  <joint name="left_j6" axis="1 0 0"/>
                  <inertial pos="0 0 0" mass="2" diaginertia="0.003 0.003 0.0008"/>
                  <geom class="link" type="sphere" size="0.04"/>
                  <body name="left_link7" pos="0 0 0">
                    <joint name="left_j7" axis="0 0 1"/>
                    <inertial pos="0 0 0.1" mass="2" diaginertia="0.003 0.003 0.0008"/>
                    <geom class="link" fromto="0 0 0 0 0 0.2" size="0.02"/>
                    <site name="left_ee" pos="0 0 0.2"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- Right arm: the left arm turned 180 deg about the base x axis -->
      <body name="right_link1" pos="0 -0.3 0" quat="0.7071067811865476 0.7071067811865476 0 0">
        <joint name="right_j1" axis="0 0 1"/>
        <inertial pos="0 0 0.05" mass="4" diaginertia="0.012 0.012 0.002"/>
        <geom class="link" fromto="0 0 0 0 0 0.1"/>
        <body name="right_link2" pos="0 0 0.1">
          <joint name="right_j2" axis="1 0 0"/>
          <inertial pos="0 0 0" mass="2" diaginertia="0.003 0.003 0.0008"/>
          <geom class="link" type="sphere" size="0.04"/>
          <body name="right_link3" pos="0 0 0">
            <joint name="right_j3" axis="0 0 1"/>
            <inertial pos="0 0 0.14142135623730953" mass="6" diaginertia="0.052 0.052 0.006"/>
            <geom class="link" fromto="0 0 0 0 0 0.28284271247461906"/>
            <body name="right_link4" pos="0 0 0.28284271247461906">
              <joint name="right_j4" axis="1 0 0"/>
              <inertial pos="0 0 0" mass="2" diaginertia="0.003 0.003 0.0008"/>
              <geom class="link" type="sphere" size="0.04"/>
              <body name="right_link5" pos="0 0 0">
                <joint name="right_j5" axis="0 0 1"/>
                <inertial pos="0 0 0.14142135623730953" mass="6" diaginertia="0.052 0.052 0.006"/>
                <geom class="link" fromto="0 0 0 0 0 0.28284271247461906"/>
                <body name="right_link6" pos="0 0 0.28284271247461906">
                  <joint name="right_j6" axis="1 0 0"/>
                  <inertial pos="0 0 0" mass="2" diaginertia="0.003 0.003 0.0008"/>
                  <geom class="link" type="sphere" size="0.04"/>
                  <body name="right_link7" pos="0 0 0">
                    <joint name="right_j7" axis="0 0 1"/>
                    <inertial pos="0 0 0.1" mass="2" diaginertia="0.003 0.003 0.0008"/>
                    <geom class="link" fromto="0 0 0 0 0 0.2" size="0.02"/>
                    <site name="right_ee" pos="0 0 0.2"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- The grasped target.  Its frame at zero Euler angles is parallel to the
         base frame; the grasp sites carry the tool-tip orientation of the
         initial configuration so that the welds hold at t = 0. -->
    <body name="target" pos="0 0 0.4">
      <freejoint name="target_free"/>
      <inertial pos="0 0 0" mass="100" diaginertia="20 20 20"/>
      <geom name="target_box" type="box" size="0.15 0.15 0.15" rgba="0.3 0.5 0.85 0.9"/>
      <site name="target_grasp_left" pos="0 0.2 0" quat="0.7071067811865476 0.7071067811865476 0 0"/>
      <site name="target_grasp_right" pos="0 -0.2 0" quat="0.7071067811865476 -0.7071067811865476 0 0"/>
    </body>
  </worldbody>

  <equality>
    <weld name="left_grasp" site1="left_ee" site2="target_grasp_left"/>
    <weld name="right_grasp" site1="right_ee" site2="target_grasp_right"/>
  </equality>

  <actuator>
    <motor name="left_m1" joint="left_j1"/>
    <motor name="left_m2" joint="left_j2"/>
    <motor name="left_m3" joint="left_j3"/>
    <motor name="left_m4" joint="left_j4"/>
    <motor name="left_m5" joint="left_j5"/>
    <motor name="left_m6" joint="left_j6"/>
    <motor name="left_m7" joint="left_j7"/>
    <motor name="right_m1" joint="right_j1"/>
    <motor name="right_m2" joint="right_j2"/>
    <motor name="right_m3" joint="right_j3"/>
    <motor name="right_m4" joint="right_j4"/>
    <motor name="right_m5" joint="right_j5"/>
    <motor name="right_m6" joint="right_j6"/>
    <motor name="right_m7" joint="right_j7"/>
  </actuator>

  <keyframe>
    <!-- The paper's initial configuration (Section 4).  qpos: base (7), left
         arm (7), right arm (7), target (7). -->
    <key name="initial" qpos="0 0 0 1 0 0 0
                              0 0.7853981633974483 0 1.5707963267948966 0 0.7853981633974483 0
                              0 -0.7853981633974483 0 -1.5707963267948966 0 -0.7853981633974483 0
                              0 0 0.4 1 0 0 0"/>
  </keyframe>
</mujoco>
