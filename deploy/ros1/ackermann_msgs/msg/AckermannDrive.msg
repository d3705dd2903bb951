# ackermann_msgs/AckermannDrive: the drive command of a car-like robot (the interface of the ROS
# package ackermann_msgs, which Debian does not package). Only the field types and names matter to
# ROS: they give the md5sum (3512e91b48d69674a0e86fadf1ea8231) that every peer checks.
# Units: rad, rad/s, m/s, m/s^2, m/s^3; steering_angle positive turns left; MuSHR reads
# steering_angle and speed only.
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
