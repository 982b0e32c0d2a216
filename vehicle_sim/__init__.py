"""A MAVLink kinematic multicopter simulator that stands in for PX4 autopilots.

``SimServer(SimConfig(count=N, base_port=...))`` runs N vehicles in-process (start/stop
or a ``with`` block); ``columba sim spawn`` runs it from the command line.
"""

from columba.gcs.mavlink.modes import FlightMode
from columba.vehicle_sim.config import ConfigError, SimConfig, VehicleLimits
from columba.vehicle_sim.server import SimServer, VehicleState

__all__ = ["ConfigError", "FlightMode", "SimConfig", "SimServer", "VehicleLimits", "VehicleState"]
