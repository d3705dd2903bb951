"""What runs on a car beside its ROS stack: the adapter's drive rules and the stand-in MuSHR mux (Python 3.8, no numpy)."""
