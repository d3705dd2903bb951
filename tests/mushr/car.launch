<!-- One MuSHR car as its own ROS software runs it, with mushr_sim's fake VESC standing in for the
     motor controller only (the tests' real chain, built by deploy/ros1-mushr.sh): MuSHR's mux
     launch (the nodelet with mux.yaml and the 6 Hz default zeros), ackermann_to_vesc,
     throttle_interpolator, the fake VESC driver and vesc_to_odom (mushr_sim's vesc.launch.xml),
     racecar_state (the car's pose, car_pose) and, with joy:=true, joy_teleop with MuSHR's
     joy_teleop.yaml (its joy_node driver is not packaged by Debian: the test publishes Joy). -->
<launch>
  <arg name="car_name" default="car" />
  <arg name="joy" default="false" />
  <group ns="$(arg car_name)">
    <group ns="mux">
      <include file="$(find ackermann_cmd_mux)/launch/mux.launch" />
    </group>
    <group ns="vesc">
      <include file="$(find mushr_sim)/launch/vesc.launch.xml">
        <arg name="mux_output_topic" value="/$(arg car_name)/mux/ackermann_cmd_mux/output" />
        <arg name="car_name" value="/$(arg car_name)" />
      </include>
    </group>
    <include file="$(find mushr_base)/launch/includes/racecar_state.launch">
      <arg name="tf_prefix" value="$(arg car_name)" />
    </include>
    <group ns="teleop" if="$(arg joy)">
      <rosparam file="$(find mushr_base)/config/joy_teleop.yaml" command="load" />
      <node pkg="mushr_base" type="joy_teleop.py" name="joy_teleop">
        <param name="car_name" value="/$(arg car_name)" />
      </node>
    </group>
  </group>
</launch>
