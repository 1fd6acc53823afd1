<!-- A 7-joint spiral arm for the lsogp MuJoCo example: seven hinges whose axes alternate
     z, y, x, z, y, x, z, links of 0.16 ... 0.09 m on a 0.10 m base column, position servos on
     every joint, no gravity (the learner then learns the kinematic map from commanded joint
     angles to the end-effector position; with gravity it would learn the sagging map, which
     works too but needs more samples). -->
<mujoco model="lsogp_spiral_arm">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 0" integrator="implicitfast"/>
  <default>
    <joint damping="2" range="-3.14 3.14" limited="false"/>
    <geom type="capsule" size="0.02" rgba="0.3 0.5 0.8 1" contype="0" conaffinity="0"/>
    <position kp="80" ctrllimited="false"/>
  </default>
  <worldbody>
    <geom type="cylinder" size="0.05 0.05" pos="0 0 0.05" rgba="0.4 0.4 0.4 1"/>
    <body name="l1" pos="0 0 0.10">
      <joint name="j1" type="hinge" axis="0 0 1"/>
      <geom fromto="0 0 0 0.16 0 0"/>
      <body name="l2" pos="0.16 0 0" euler="0.6 0 0">
        <joint name="j2" type="hinge" axis="0 1 0"/>
        <geom fromto="0 0 0 0.15 0 0"/>
        <body name="l3" pos="0.15 0 0" euler="0.6 0 0">
          <joint name="j3" type="hinge" axis="1 0 0"/>
          <geom fromto="0 0 0 0 0 0.14"/>
          <body name="l4" pos="0 0 0.14" euler="0.6 0 0">
            <joint name="j4" type="hinge" axis="0 0 1"/>
            <geom fromto="0 0 0 0.13 0 0"/>
            <body name="l5" pos="0.13 0 0" euler="0.6 0 0">
              <joint name="j5" type="hinge" axis="0 1 0"/>
              <geom fromto="0 0 0 0.12 0 0"/>
              <body name="l6" pos="0.12 0 0" euler="0.6 0 0">
                <joint name="j6" type="hinge" axis="1 0 0"/>
                <geom fromto="0 0 0 0 0 0.11"/>
                <body name="l7" pos="0 0 0.11" euler="0.6 0 0">
                  <joint name="j7" type="hinge" axis="0 0 1"/>
                  <geom fromto="0 0 0 0.09 0 0"/>
                  <site name="ee" pos="0.09 0 0" size="0.015" rgba="1 0.3 0.2 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position joint="j1"/>
    <position joint="j2"/>
    <position joint="j3"/>
    <position joint="j4"/>
    <position joint="j5"/>
    <position joint="j6"/>
    <position joint="j7"/>
  </actuator>
</mujoco>
