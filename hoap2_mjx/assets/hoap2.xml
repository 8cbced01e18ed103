<!--
  Fujitsu HOAP-2 (25 DoF, 7.16 kg) with an unknown flat obstacle under the landing (right) foot.

  Written for hoap2-mjx from the numbers in shared/hoap2/hoap2_params.yaml (see SOURCES.md there).
  Frame: z up, x forward, y left; the robot origin is the waist joint axis (body_joint_1).
  Kinematic skeleton (tree, anchors, axes, names) = Webots R2025a proto. Masses = Webots (all 28).
  Where Webots has no centre of mass / inertia (point masses on a 1 mm FAKE_BOX) the Choreonoid
  value of the same link (same mass) is used; each such choice is commented at the body.

  Modelling decisions (each is a default; see docs/design.md):
  * Contact: only sole spheres touch the world, through explicit <pair>s (every geom has
    contype = conaffinity = 0). Each sole is four r = 5 mm spheres at the corners of the
    Webots touch plate (x in [-0.0358, 0.0582], y in [-0.031, 0.031], bottom 0.0405 below the
    ankle axis), not a box: MJX 3.17's box-box collision gives NaN gradients when the sole is
    parallel to the obstacle top (DESIGN.md 6.3) and box pairs cost throughput.
    The stance (left) sole is paired with the floor only; the right sole with floor and obstacle.
  * Contact softness: solref (timeconst 5 ms = 5 dt, critical damping), the paper's "slightly
    soft" contact; friction 1.0 as in the lab's Choreonoid runs.
  * Time step 1 ms (the lab's Choreonoid dt): a 1 m/s impact moves the sole 1 mm per step, one
    fifth of the contact time constant.
  * Solver: Newton, 4 iterations (converged: the paper's runs have the same impact forces at 4
    and 10, docs/solver_iterations.md; plant.physics.SOLVER_ITERATIONS, whose loop reverse mode
    differentiates), 4 line-search iterations, eulerdamp off (no joint damping to integrate).
  * Armature 5e-4 kg m^2 on every hinge: the data has no rotor inertia and the hand/head links
    are ~6e-6 kg m^2 about their axes; geared servos reflect inertia of this order, and it
    keeps stiff joint-level loops stable at 1 ms (DESIGN.md 2). Low end of the 5e-4..1e-3
    range so that the arms' inertia stays close to the link data.
  * Joint ranges are stored but not enforced by the simulator (limited="false"): the limit
    rows would add 25 constraint rows per step; range and speed violations are reported as
    metrics instead.
  * Motors: torque actuators, gear 1, +-9 N m (Webots' uniform value; no measured HOAP-2 limit).
-->
<mujoco model="hoap2">
  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler" solver="Newton"
          iterations="4" ls_iterations="4" cone="pyramidal" jacobian="dense">
    <flag eulerdamp="disable"/>
  </option>
  <size njmax="64" nconmax="16"/>

  <default>
    <joint type="hinge" armature="0.0005" damping="0" limited="false"/>
    <geom contype="0" conaffinity="0" group="1" material="shell"/>
    <motor gear="1" ctrllimited="true" ctrlrange="-9 9"/>
    <default class="sole">
      <geom type="sphere" size="0.005" group="3" rgba="0.9 0.2 0.2 1"/>
    </default>
    <default class="fall">
      <site size="0.006" group="4" rgba="1 0.5 0 1"/>
    </default>
  </default>

  <visual>
    <!-- offscreen buffer: the largest frame hoap2_mjx.render draws (1280 x 960) -->
    <global offwidth="1280" offheight="960"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>
    <quality shadowsize="4096"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512"
             rgb1="0.82 0.84 0.87" rgb2="0.72 0.74 0.77"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>
    <material name="obstacle" rgba="0.85 0.55 0.25 1"/>
    <material name="dark" rgba="0.2 0.2 0.25 1"/>
    <material name="shell" rgba="0.78 0.8 0.86 1"/>
    <material name="blue" rgba="0.25 0.4 0.75 1"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.4 -0.6 1.2" dir="-0.3 0.5 -1" diffuse="0.8 0.8 0.8"/>
    <light name="fill" pos="-0.5 0.5 1.0" dir="0.4 -0.4 -1" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" group="0"/>
    <!-- Unknown obstacle: half-sizes and position are overwritten per scenario by
         hoap2_mjx.scenario.apply_scenario (top face at the obstacle height; height 0 sinks it
         1 cm below the floor). This default is the paper's 0.02 m obstacle. -->
    <geom name="obstacle" type="box" size="0.1 0.05 0.05" pos="0.2042 -0.05 -0.03"
          material="obstacle" group="0"/>
    <!-- The floor the swing (right) sole lands on: the floor itself (z = 0) unless the scenario
         is a step down (obstacle height < 0), where apply_scenario lowers it to the step's depth
         and makes the obstacle box the upper level the right foot starts on. Only the right
         sole's floor pairs use it; hidden (group 3): at z = 0 it coincides with the floor. -->
    <geom name="landing_floor" type="plane" size="0 0 0.05" material="grid" group="3"/>
    <camera name="side" pos="0.07 -1.15 0.36" xyaxes="1 0 0 0 0.104 0.995" fovy="35"/>
    <camera name="front" pos="1.05 -0.45 0.42" xyaxes="0.387 0.922 0 -0.183 0.077 0.98" fovy="40"/>

    <!-- ================================================================ torso (free base) -->
    <body name="torso" pos="0 0 0.268705">
      <freejoint name="root"/>
      <!-- Webots BODY_JOINT1_PHYSICS -->
      <inertial mass="2.37622" pos="-0.03 0.000279815 0.0671529"
                fullinertia="0.008602 0.011272 0.009781 -0.000016 0.000478 -0.000003"/>
      <geom type="box" size="0.05 0.067 0.0675" pos="-0.021 0 0.056" material="shell"/>
      <geom type="box" size="0.0315 0.067 0.0665" pos="-0.099 0 0.09" material="dark"/>
      <geom type="box" size="0.0215 0.067 0.0265" pos="-0.089 0 -0.005" material="dark"/>
      <geom type="box" size="0.004 0.03 0.03" pos="0.03 0 0.07" material="blue"/>
      <site name="torso_imu" pos="0 0 0" size="0.005"/>
      <!-- fall sensors: corners of the torso shell and battery pack -->
      <site name="fall_torso_fl_lo" class="fall" pos="0.029 0.067 -0.0115"/>
      <site name="fall_torso_fr_lo" class="fall" pos="0.029 -0.067 -0.0115"/>
      <site name="fall_torso_fl_hi" class="fall" pos="0.029 0.067 0.1235"/>
      <site name="fall_torso_fr_hi" class="fall" pos="0.029 -0.067 0.1235"/>
      <site name="fall_torso_bl_lo" class="fall" pos="-0.1305 0.067 0.0235"/>
      <site name="fall_torso_br_lo" class="fall" pos="-0.1305 -0.067 0.0235"/>
      <site name="fall_torso_bl_hi" class="fall" pos="-0.1305 0.067 0.1565"/>
      <site name="fall_torso_br_hi" class="fall" pos="-0.1305 -0.067 0.1565"/>

      <!-- ============================================================== pelvis -->
      <body name="pelvis">
        <joint name="body_joint_1" axis="0 -1 0" range="-0.017453 1.5708"/>
        <!-- Webots BODY_JOINT2_PHYSICS (rod-like inertia, principal 6.2e-7 / 3.45e-4 / 3.45e-4) -->
        <inertial mass="0.49768" pos="-0.025737 0.000362732 0.00556017"
                  fullinertia="0.000016 0.000345 0.000330 0.000005 0.000071 -0.000001"/>
        <geom type="box" size="0.0185 0.06675 0.02325" pos="-0.034 0 0" material="shell"/>

        <!-- ============================================================ left leg -->
        <body name="l_hip_yaw" pos="-0.034 0.039 -0.055">
          <joint name="lleg_joint_1" axis="0 0 1" range="-0.541052 1.58825"/>
          <!-- Webots: point mass; COM/inertia = Choreonoid link of the same mass -->
          <inertial mass="0.039388" pos="0.00383869 0 0.0219162"
                    fullinertia="9.5769e-06 2.77458e-05 2.37104e-05 0 1.29805e-06 0"/>
          <geom type="box" size="0.0175 0.0125 0.02" pos="0 0 0.0215" material="dark"/>
          <body name="l_hip_pitch">
            <joint name="lleg_joint_3" axis="0 1 0" range="-1.43117 1.23918"/>
            <!-- Webots keeps the 0.4385 kg thigh mass here as a point; as SOURCES.md suggests,
                 this intermediate body takes the Choreonoid roll-link inertial (0.1727 kg) and
                 l_thigh the Choreonoid thigh inertial (0.4385 kg): total mass unchanged. -->
            <inertial mass="0.172696" pos="0.0034717 0.000632384 -0.00328965"
                      fullinertia="4.51248e-05 5.5582e-05 6.30681e-05 3.50678e-07 1.01227e-06 -2.93348e-07"/>
            <geom type="box" size="0.0215 0.027 0.015" material="dark"/>
            <body name="l_thigh">
              <joint name="lleg_joint_2" axis="1 0 0" range="-0.36652 0.541052"/>
              <inertial mass="0.438537" pos="0.00757808 0.00134158 -0.0719284"
                        fullinertia="0.000473478 0.000436352 0.000231801 1.0435e-05 1.49663e-05 -1.45158e-05"/>
              <geom type="box" size="0.026 0.0315 0.055" pos="0.013 0 -0.045" material="shell"/>
              <body name="l_shank" pos="0 0 -0.1">
                <joint name="lleg_joint_4" axis="0 1 0" range="-0.017453 2.26893"/>
                <!-- Webots LLEG_JOINT4_PHYSICS -->
                <inertial mass="0.285827" pos="0.0117225 0.00297242 -0.0429459"
                          fullinertia="0.000532 0.000529 0.000112 0.000001 0.000069 -0.000005"/>
                <geom type="box" size="0.0275 0.0315 0.05" pos="0.008 0 -0.05" material="shell"/>
                <geom type="cylinder" size="0.022 0.03" pos="0.0082 0 0" zaxis="0 1 0" material="dark"/>
                <site name="fall_l_knee" class="fall" pos="0.0082 0 0"/>
                <body name="l_ankle" pos="0 0 -0.1">
                  <joint name="lleg_joint_5" axis="0 1 0" range="-1.06465 1.06465"/>
                  <!-- Webots inertia [2e-6 6e-6 4e-6] sits exactly on the triangle-inequality
                       limit and is ~10x below Choreonoid: Choreonoid inertia, Webots mass/COM -->
                  <inertial mass="0.171128" pos="0.00465209 0.000781354 0.0032429"
                            fullinertia="4.59261e-05 5.11179e-05 5.94459e-05 6.5051e-07 -4.08202e-07 4.99529e-07"/>
                  <geom type="cylinder" size="0.008 0.033" zaxis="1 0 0" material="dark"/>
                  <body name="l_foot">
                    <joint name="lleg_joint_6" axis="1 0 0" range="-0.43633 0.43633"/>
                    <!-- Webots LLEG_JOINT6_PHYSICS -->
                    <inertial mass="0.136753" pos="0.00382498 -7.8506e-05 -0.0248732"
                              fullinertia="0.000079 0.000139 0.000156 0 -0.000008 0"/>
                    <geom type="box" size="0.0475 0.0325 0.0195" pos="0.01 0 -0.015" material="shell"/>
                    <site name="l_sole" pos="0.0112 0 -0.0405" size="0.004"/>
                    <body name="l_sole_plate" pos="0.0112 0 -0.033">
                      <!-- Webots touch-sensor plate, 0.02 kg solid box, welded to the foot -->
                      <inertial mass="0.02" pos="0 0 0" diaginertia="6.78e-06 1.51e-05 2.113e-05"/>
                      <geom type="box" size="0.047 0.031 0.0075" material="dark"/>
                      <geom name="l_sole_hl" class="sole" pos="-0.047 0.031 -0.0025"/>
                      <geom name="l_sole_hr" class="sole" pos="-0.047 -0.031 -0.0025"/>
                      <geom name="l_sole_tl" class="sole" pos="0.047 0.031 -0.0025"/>
                      <geom name="l_sole_tr" class="sole" pos="0.047 -0.031 -0.0025"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>

        <!-- ============================================================ right leg -->
        <body name="r_hip_yaw" pos="-0.034 -0.039 -0.055">
          <joint name="rleg_joint_1" axis="0 0 1" range="-1.58825 0.541052"/>
          <!-- Webots: point mass; COM/inertia = Choreonoid link of the same mass -->
          <inertial mass="0.039388" pos="0.00383869 0 0.0219162"
                    fullinertia="9.5769e-06 2.77458e-05 2.37104e-05 0 1.29806e-06 0"/>
          <geom type="box" size="0.0175 0.0125 0.02" pos="0 0 0.0215" material="dark"/>
          <body name="r_hip_pitch">
            <joint name="rleg_joint_3" axis="0 1 0" range="-1.43117 1.23918"/>
            <!-- as l_hip_pitch: Choreonoid roll-link inertial here, thigh inertial on r_thigh -->
            <inertial mass="0.172696" pos="0.0034717 -0.00050103 -0.00328966"
                      fullinertia="4.51904e-05 5.5582e-05 6.31338e-05 -3.28855e-07 1.01226e-06 6.18885e-07"/>
            <geom type="box" size="0.0215 0.027 0.015" material="dark"/>
            <body name="r_thigh">
              <joint name="rleg_joint_2" axis="1 0 0" range="-0.541052 0.36652"/>
              <inertial mass="0.438575" pos="0.0075828 -0.00142801 -0.0718179"
                        fullinertia="0.000472676 0.000435755 0.000231713 -9.52495e-06 1.44579e-05 1.3233e-05"/>
              <geom type="box" size="0.026 0.0315 0.055" pos="0.013 0 -0.045" material="shell"/>
              <body name="r_shank" pos="0 0 -0.1">
                <joint name="rleg_joint_4" axis="0 1 0" range="-0.017453 2.26893"/>
                <!-- Webots reuses the left shank (COM y and products not mirrored); mirrored here:
                     y -> -y flips COM y, ixy and iyz. -->
                <inertial mass="0.285827" pos="0.0117225 -0.00297242 -0.0429459"
                          fullinertia="0.000532 0.000529 0.000112 -0.000001 0.000069 0.000005"/>
                <geom type="box" size="0.0275 0.0315 0.05" pos="0.008 0 -0.05" material="shell"/>
                <geom type="cylinder" size="0.022 0.03" pos="0.0082 0 0" zaxis="0 1 0" material="dark"/>
                <site name="fall_r_knee" class="fall" pos="0.0082 0 0"/>
                <body name="r_ankle" pos="0 0 -0.1">
                  <joint name="rleg_joint_5" axis="0 1 0" range="-1.06465 1.06465"/>
                  <!-- as l_ankle: Choreonoid right-ankle inertia and COM y, Webots mass -->
                  <inertial mass="0.171128" pos="0.00465209 -0.000732177 0.00324289"
                            fullinertia="4.59388e-05 5.11179e-05 5.94587e-05 -5.54424e-07 -4.08202e-07 -7.20727e-08"/>
                  <geom type="cylinder" size="0.008 0.033" zaxis="1 0 0" material="dark"/>
                  <body name="r_foot">
                    <joint name="rleg_joint_6" axis="1 0 0" range="-0.43633 0.43633"/>
                    <inertial mass="0.136753" pos="0.00382498 -7.8506e-05 -0.0248732"
                              fullinertia="0.000079 0.000139 0.000156 0 -0.000008 0"/>
                    <geom type="box" size="0.0475 0.0325 0.0195" pos="0.01 0 -0.015" material="shell"/>
                    <site name="r_sole" pos="0.0112 0 -0.0405" size="0.004"/>
                    <body name="r_sole_plate" pos="0.0112 0 -0.033">
                      <!-- right plate: not given in Webots; the same 0.02 kg solid box as the left -->
                      <inertial mass="0.02" pos="0 0 0" diaginertia="6.78e-06 1.51e-05 2.113e-05"/>
                      <geom type="box" size="0.047 0.031 0.0075" material="dark"/>
                      <geom name="r_sole_hl" class="sole" pos="-0.047 0.031 -0.0025"/>
                      <geom name="r_sole_hr" class="sole" pos="-0.047 -0.031 -0.0025"/>
                      <geom name="r_sole_tl" class="sole" pos="0.047 0.031 -0.0025"/>
                      <geom name="r_sole_tr" class="sole" pos="0.047 -0.031 -0.0025"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- ============================================================== left arm -->
      <body name="l_arm_base" pos="-0.034 0.0995 0.09">
        <joint name="larm_joint_1" axis="0 1 0" range="-1.5882 2.6354"/>
        <!-- Webots: point mass; COM/inertia = Choreonoid LARM1 (same mass, same frame) -->
        <inertial mass="0.199031" pos="-5.69861e-05 -0.0110127 -0.0359362"
                  fullinertia="0.000142087 0.000117938 6.52462e-05 -7.51502e-08 -5.75829e-08 3.3901e-05"/>
        <geom type="cylinder" size="0.014 0.04" pos="0 -0.05 0" zaxis="0 1 0" material="dark"/>
        <body name="l_shoulder">
          <joint name="larm_joint_2" axis="0 0 1" range="-0.0175 1.6755"/>
          <inertial mass="0.201439" pos="0.00991179 -0.00010261 -0.00228301"
                    fullinertia="0.000258 0.000278 0.000086 0 -0.00002 0"/>
          <geom type="box" size="0.0265 0.022 0.048" pos="0.0045 0 -0.021" material="shell"/>
          <body name="l_upper_arm">
            <joint name="larm_joint_3" axis="1 0 0" range="-1.5882 1.5882"/>
            <inertial mass="0.218287" pos="0.0683622 -0.00294852 -2.62609e-05"
                      fullinertia="0.000056 0.000105 0.000117 0.000002 0 0"/>
            <geom type="box" size="0.0335 0.021 0.0175" pos="0.066 0 0" material="shell"/>
            <body name="l_lower_arm" pos="0.101 0 0">
              <joint name="larm_joint_4" axis="0 1 0" range="-2.0071 0.01745"/>
              <inertial mass="0.167592" pos="0.0462509 -0.00506704 -0.00529933"
                        fullinertia="0.000043 0.000105 0.000120 0.000004 0.000009 -0.000003"/>
              <geom type="box" size="0.01 0.0205 0.011" pos="0.008 0 0.003" material="dark"/>
              <geom type="box" size="0.03 0.021 0.015" pos="0.05 0 -0.003" material="shell"/>
              <body name="l_hand" pos="0.1 0 0">
                <joint name="larm_joint_5" axis="1 0 0" range="-1.0472 1.0472"/>
                <!-- Webots COM [0 0 0] looks like a placeholder: centre of the hand box -->
                <inertial mass="0.0472" pos="0.015 0.01 0"
                          fullinertia="0.000006 0.000027 0.000031 -0.000007 0 0"/>
                <geom type="box" size="0.0311 0.0025 0.01" pos="0.015 0.01 0" material="dark"/>
                <site name="fall_l_hand" class="fall" pos="0.046 0.01 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- ============================================================== right arm -->
      <body name="r_arm_base" pos="-0.034 -0.0995 0.09">
        <joint name="rarm_joint_1" axis="0 1 0" range="-1.5882 2.6354"/>
        <!-- Webots: point mass; COM/inertia = Choreonoid RARM1 (same mass, same frame) -->
        <inertial mass="0.199031" pos="5.69887e-05 0.0110127 -0.0359362"
                  fullinertia="0.000142087 0.000117938 6.52462e-05 -7.51591e-08 5.7584e-08 -3.3901e-05"/>
        <geom type="cylinder" size="0.014 0.04" pos="0 0.05 0" zaxis="0 1 0" material="dark"/>
        <body name="r_shoulder">
          <joint name="rarm_joint_2" axis="0 0 1" range="-1.6755 0.0175"/>
          <inertial mass="0.201439" pos="0.00991179 -1.0018e-05 -0.00228428"
                    fullinertia="0.000258 0.000278 0.000086 0 -0.00002 0"/>
          <geom type="box" size="0.0265 0.022 0.048" pos="0.0045 0 -0.021" material="shell"/>
          <body name="r_upper_arm">
            <joint name="rarm_joint_3" axis="1 0 0" range="-1.5882 1.5882"/>
            <inertial mass="0.220645" pos="0.0686287 0.00296507 7.84781e-05"
                      fullinertia="0.000057 0.000107 0.000118 -0.000002 0 0"/>
            <geom type="box" size="0.0335 0.021 0.0175" pos="0.066 0 0" material="shell"/>
            <body name="r_lower_arm" pos="0.101 0 0">
              <joint name="rarm_joint_4" axis="0 1 0" range="-2.0071 0.01745"/>
              <inertial mass="0.167552" pos="0.0462381 0.00506243 -0.00529577"
                        fullinertia="0.000043 0.000105 0.000119 -0.000004 0.000009 0.000003"/>
              <geom type="box" size="0.01 0.0205 0.011" pos="0.008 0 0.003" material="dark"/>
              <geom type="box" size="0.03 0.021 0.015" pos="0.05 0 -0.003" material="shell"/>
              <body name="r_hand" pos="0.1 0 0">
                <joint name="rarm_joint_5" axis="1 0 0" range="-1.0472 1.0472"/>
                <inertial mass="0.0472" pos="0.015 -0.01 0"
                          fullinertia="0.000006 0.000027 0.000031 -0.000007 0 0"/>
                <geom type="box" size="0.0311 0.0025 0.01" pos="0.015 -0.01 0" material="dark"/>
                <site name="fall_r_hand" class="fall" pos="0.046 -0.01 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- ============================================================== head -->
      <body name="neck" pos="-0.034 0 0.09">
        <joint name="head_joint_1" axis="0 0 1" range="-1.0472 1.0472"/>
        <!-- Webots: point mass; Choreonoid HEAD1, COM shifted +0.081 z for the frame offset -->
        <inertial mass="0.0208892" pos="0.0020678 0.000598154 0.0568043"
                  fullinertia="9.51077e-06 6.4049e-06 4.97111e-06 -7.41228e-08 -1.05256e-06 -3.02325e-07"/>
        <geom type="cylinder" size="0.012 0.03" pos="0 0 0.063" material="dark"/>
        <body name="head" pos="0.008 0 0.081">
          <joint name="head_joint_2" axis="0 1 0" range="-0.2618 1.0472"/>
          <inertial mass="0.0669886" pos="0.000529511 -0.000235569 0.00394438"
                    fullinertia="0.000047 0.000047 0.000039 0 0 0"/>
          <geom type="sphere" size="0.038" pos="0 0 -0.007" material="shell"/>
          <geom type="box" size="0.004 0.012 0.006" pos="0.036 0.015 0" material="dark"/>
          <geom type="box" size="0.004 0.012 0.006" pos="0.036 -0.015 0" material="dark"/>
          <site name="fall_head" class="fall" pos="0 0 -0.007"/>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- explicit pairs: the only collisions in the model. friction: tangential 1.0 (Choreonoid);
         the torsional/rolling entries are unused with condim 3. -->
    <pair geom1="floor" geom2="l_sole_hl" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="floor" geom2="l_sole_hr" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="floor" geom2="l_sole_tl" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="floor" geom2="l_sole_tr" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="landing_floor" geom2="r_sole_hl" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="landing_floor" geom2="r_sole_hr" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="landing_floor" geom2="r_sole_tl" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="landing_floor" geom2="r_sole_tr" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="obstacle" geom2="r_sole_hl" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="obstacle" geom2="r_sole_hr" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="obstacle" geom2="r_sole_tl" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
    <pair geom1="obstacle" geom2="r_sole_tr" condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.005 1"/>
  </contact>

  <actuator>
    <motor name="body_joint_1" joint="body_joint_1"/>
    <motor name="lleg_joint_1" joint="lleg_joint_1"/>
    <motor name="lleg_joint_3" joint="lleg_joint_3"/>
    <motor name="lleg_joint_2" joint="lleg_joint_2"/>
    <motor name="lleg_joint_4" joint="lleg_joint_4"/>
    <motor name="lleg_joint_5" joint="lleg_joint_5"/>
    <motor name="lleg_joint_6" joint="lleg_joint_6"/>
    <motor name="rleg_joint_1" joint="rleg_joint_1"/>
    <motor name="rleg_joint_3" joint="rleg_joint_3"/>
    <motor name="rleg_joint_2" joint="rleg_joint_2"/>
    <motor name="rleg_joint_4" joint="rleg_joint_4"/>
    <motor name="rleg_joint_5" joint="rleg_joint_5"/>
    <motor name="rleg_joint_6" joint="rleg_joint_6"/>
    <motor name="larm_joint_1" joint="larm_joint_1"/>
    <motor name="larm_joint_2" joint="larm_joint_2"/>
    <motor name="larm_joint_3" joint="larm_joint_3"/>
    <motor name="larm_joint_4" joint="larm_joint_4"/>
    <motor name="larm_joint_5" joint="larm_joint_5"/>
    <motor name="rarm_joint_1" joint="rarm_joint_1"/>
    <motor name="rarm_joint_2" joint="rarm_joint_2"/>
    <motor name="rarm_joint_3" joint="rarm_joint_3"/>
    <motor name="rarm_joint_4" joint="rarm_joint_4"/>
    <motor name="rarm_joint_5" joint="rarm_joint_5"/>
    <motor name="head_joint_1" joint="head_joint_1"/>
    <motor name="head_joint_2" joint="head_joint_2"/>
  </actuator>

  <keyframe>
    <!-- stand: the lab's initial pose (hip pitch -30 deg, knee 60 deg, ankle -30 deg, shoulder
         pitch 100 deg, elbow -30 deg) in Webots signs; soles flat, sphere bottoms on z = 0:
         waist height = 0.0405 + 2 * 0.1 cos 30 deg + 0.055 = 0.268705 m. -->
    <key name="stand"
         qpos="0 0 0.268705 1 0 0 0
               0
               0 -0.523599 0 1.047198 -0.523599 0
               0 -0.523599 0 1.047198 -0.523599 0
               1.745329 0 0 -0.523599 0
               1.745329 0 0 -0.523599 0
               0 0"/>
  </keyframe>
</mujoco>
