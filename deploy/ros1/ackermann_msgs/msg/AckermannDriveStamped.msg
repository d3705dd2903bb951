# ackermann_msgs/AckermannDriveStamped: a drive command with a header (md5sum
# 1fd5d7f58889cefd44d29f6653240d0c). MuSHR's command mux takes it on every input.
Header header
AckermannDrive drive
