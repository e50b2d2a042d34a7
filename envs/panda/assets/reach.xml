<mujoco model="panda_reach">
  <compiler angle="radian" autolimits="true" fusestatic="true"/>
  <option timestep="0.008" integrator="implicitfast" gravity="0 0 -9.81" iterations="1" ls_iterations="4" tolerance="1e-06"/>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.95 0.95 0.95 1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 -0.4" size="3 3 0.1" contype="0" conaffinity="0" friction="0.25 0.005 0.0001" rgba="0.5 0.5 0.5 1"/>
    <geom name="table" type="box" pos="-0.3 0 -0.2" size="0.55 0.35 0.2" contype="0" conaffinity="0" friction="0.25 0.005 0.0001" rgba="0.6 0.5 0.4 1"/>
    <body name="link0" pos="-0.6 0 0">
      <geom name="link0_vis" type="cylinder" size="0.06 0.07" pos="0 0 0.07"/>
      <body name="link1" pos="0 0 0.333" quat="1 0 0 0" gravcomp="1">
        <inertial pos="0 -0.04 -0.05" mass="2.7" diaginertia="0.020565 0.016785 0.009225"/>
        <joint name="joint1" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.3" solreflimit="0.016 1" actuatorgravcomp="true" actuatorfrcrange="-87.0 87.0"/>
        <geom name="link1" type="capsule" fromto="0 0 -0.19 0 0 0" size="0.06"/>
        <body name="link2" pos="0 0 0" quat="0.7071067812 -0.7071067812 0 0" gravcomp="1">
          <inertial pos="0 -0.04 0.06" mass="2.73" diaginertia="0.01758575 0.0093275 0.01376375"/>
          <joint name="joint2" type="hinge" axis="0 0 1" range="-1.7628 1.7628" armature="0.3" solreflimit="0.016 1" actuatorgravcomp="true" actuatorfrcrange="-87.0 87.0"/>
          <geom name="link2" type="capsule" fromto="0 0 0 0 -0.316 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="0.7071067812 0.7071067812 0 0" gravcomp="1">
            <inertial pos="0.01 0.01 -0.05" mass="2.04" diaginertia="0.010285 0.013141 0.00697"/>
            <joint name="joint3" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.3" solreflimit="0.016 1" actuatorgravcomp="true" actuatorfrcrange="-87.0 87.0"/>
            <geom name="link3" type="capsule" fromto="0 0 -0.12 0.0825 0 0" size="0.06"/>
            <body name="link4" pos="0.0825 0 0" quat="0.7071067812 0.7071067812 0 0" gravcomp="1">
              <inertial pos="-0.03 0.03 0.02" mass="2.08" diaginertia="0.007106666667 0.007106666667 0.01001866667"/>
              <joint name="joint4" type="hinge" axis="0 0 1" range="-3.0718 -0.0698" armature="0.3" solreflimit="0.016 1" actuatorgravcomp="true" actuatorfrcrange="-87.0 87.0"/>
              <geom name="link4" type="capsule" fromto="0 0 0 -0.0825 0.12 0" size="0.06"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.7071067812 -0.7071067812 0 0" gravcomp="1">
                <inertial pos="0 0.04 -0.12" mass="3.0" diaginertia="0.0325 0.025525 0.013025"/>
                <joint name="joint5" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" solreflimit="0.016 1" actuatorgravcomp="true" actuatorfrcrange="-12.0 12.0"/>
                <geom name="link5" type="capsule" fromto="0 0 -0.26 0 0 0" size="0.05"/>
                <body name="link6" pos="0 0 0" quat="0.7071067812 0.7071067812 0 0" gravcomp="1">
                  <inertial pos="0.04 0 0" mass="1.3" diaginertia="0.002394166667 0.004214166667 0.004441666667"/>
                  <joint name="joint6" type="hinge" axis="0 0 1" range="-0.0175 3.7525" armature="0.1" solreflimit="0.016 1" actuatorgravcomp="true" actuatorfrcrange="-120.0 120.0"/>
                  <geom name="link6" type="capsule" fromto="0 0 0 0.088 0 0" size="0.05"/>
                  <site name="table_spring_link60" pos="0 0 0" size="0.05" rgba="0 0 0 0"/>
                  <site name="table_spring_link61" pos="0.088 0 0" size="0.05" rgba="0 0 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="0.7071067812 0.7071067812 0 0" gravcomp="1">
                    <inertial pos="0 0 0.08" mass="0.2" diaginertia="0.000333333333 0.000333333333 0.000333333333"/>
                    <joint name="joint7" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" solreflimit="0.016 1" actuatorgravcomp="true" actuatorfrcrange="-120.0 120.0"/>
                    <geom name="link7" type="capsule" fromto="0 0 0 0 0 0.107" size="0.04"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795325 0 0 -0.3826834324" gravcomp="1">
                      <inertial pos="0 0 0.0476039604" mass="1.01" diaginertia="0.004730166667 0.001321416667 0.00401475"/>
                      <geom name="hand" type="capsule" fromto="0 -0.075 0.033 0 0.075 0.033" size="0.033"/>
                      <geom name="fingers" type="capsule" fromto="0 0 0.0734 0 0 0.097" size="0.015" contype="0" conaffinity="0" friction="0.5 0.005 0.0001"/>
                      <site name="table_spring_hand0" pos="0 -0.075 0.033" size="0.033" rgba="0 0 0 0"/>
                      <site name="table_spring_hand1" pos="0 0.075 0.033" size="0.033" rgba="0 0 0 0"/>
                      <site name="table_spring_fingers0" pos="0 0 0.0734" size="0.015" rgba="0 0 0 0"/>
                      <site name="table_spring_fingers1" pos="0 0 0.097" size="0.015" rgba="0 0 0 0"/>
                      <site name="ee" pos="0 0 0.105" size="0.005" rgba="1 0 0 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="actuator1" joint="joint1" kp="10360.2" kv="296.005" ctrlrange="-2.8973 2.8973" forcelimited="true" forcerange="-87.0 87.0"/>
    <position name="actuator2" joint="joint2" kp="11964.8" kv="341.851" ctrlrange="-1.7628 1.7628" forcelimited="true" forcerange="-87.0 87.0"/>
    <position name="actuator3" joint="joint3" kp="7685.65" kv="219.59" ctrlrange="-2.8973 2.8973" forcelimited="true" forcerange="-87.0 87.0"/>
    <position name="actuator4" joint="joint4" kp="5741.21" kv="164.035" ctrlrange="-3.0718 -0.0698" forcelimited="true" forcerange="-87.0 87.0"/>
    <position name="actuator5" joint="joint5" kp="640.092" kv="18.2884" ctrlrange="-2.8973 2.8973" forcelimited="true" forcerange="-12.0 12.0"/>
    <position name="actuator6" joint="joint6" kp="700.544" kv="20.0155" ctrlrange="-0.0175 3.7525" forcelimited="true" forcerange="-120.0 120.0"/>
    <position name="actuator7" joint="joint7" kp="511.306" kv="14.6087" ctrlrange="-2.8973 2.8973" forcelimited="true" forcerange="-120.0 120.0"/>
  </actuator>
</mujoco>
