"""A MAVLink kinematic multicopter simulator that stands in for PX4 autopilots."""
