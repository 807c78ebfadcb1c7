<!--
  Franka Emika Panda arm, mesh-free (capsule visual geoms only), for bundlewarp's "franka" scene.

  Carried values (all SI units):
  - kinematics (link frames, joint axes), joint ranges, link masses, centres of mass and inertia
    tensors, armature 0.1 kg m^2 and viscous damping 1 N m s/rad per joint: as in the MuJoCo
    Menagerie model "franka_emika_panda" (Google DeepMind, Apache-2.0,
    https://github.com/google-deepmind/mujoco_menagerie), whose kinematics and inertials follow
    Franka Emika's "franka_ros" description (Apache-2.0, https://github.com/frankaemika/franka_ros)
    and the Panda's published Denavit-Hartenberg parameters (Franka Control Interface documentation).
  - joint torque limits 87, 87, 87, 87, 12, 12, 12 N m (Franka datasheet), written as
    actuatorfrcrange (informative: bundlewarp clamps its own torques; nothing here actuates).
  - no gripper: the "flange" site is the end-effector point (0.107 m along link7 z); a payload of
    0-200 g is added there per world by bundlewarp.scenes.franka, not in this file.
  Geoms are capsules in class "visual" (no contacts, no mass: the <inertial> elements define mass).
  This file is our own text; only the numerical values come from the sources above.
-->
<mujoco model="panda_capsules">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 -9.81"/>

  <default>
    <default class="panda">
      <joint type="hinge" axis="0 0 1" armature="0.1" damping="1" range="-2.8973 2.8973"/>
      <default class="visual">
        <geom type="capsule" contype="0" conaffinity="0" group="2" mass="0" rgba="0.9 0.9 0.9 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="panda">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
      <geom class="visual" size="0.06" fromto="0 0 0.03 0 0 0.2"/>
      <body name="link1" pos="0 0 0.333">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762"
                  fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <joint name="joint1" actuatorfrcrange="-87 87"/>
        <geom class="visual" size="0.06" fromto="0 0 -0.13 0 0 0"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495"
                    fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
          <joint name="joint2" range="-1.7628 1.7628" actuatorfrcrange="-87 87"/>
          <geom class="visual" size="0.06" fromto="0 0 0 0 -0.2 0"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2"
                      fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
            <joint name="joint3" actuatorfrcrange="-87 87"/>
            <geom class="visual" size="0.055" fromto="0 0 -0.12 0.0825 0 0"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2"
                        fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
              <joint name="joint4" range="-3.0718 -0.0698" actuatorfrcrange="-87 87"/>
              <geom class="visual" size="0.055" fromto="0 0 0 -0.0825 0.384 0"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2"
                          fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
                <joint name="joint5" actuatorfrcrange="-12 12"/>
                <geom class="visual" size="0.05" fromto="0 0 -0.22 0 0.06 -0.03"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2"
                            fullinertia="1.964e-03 4.354e-03 5.433e-03 1.09e-04 -1.158e-03 3.41e-04"/>
                  <joint name="joint6" range="-0.0175 3.7525" actuatorfrcrange="-12 12"/>
                  <geom class="visual" size="0.045" fromto="0 0 0 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="7.35522e-01" pos="1.0517e-2 -4.252e-3 6.1597e-2"
                              fullinertia="1.2516e-02 1.0027e-02 4.815e-03 -4.28e-04 -1.196e-03 -7.41e-04"/>
                    <joint name="joint7" actuatorfrcrange="-12 12"/>
                    <geom class="visual" size="0.04" fromto="0 0 -0.02 0 0 0.1"/>
                    <site name="flange" pos="0 0 0.107" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
