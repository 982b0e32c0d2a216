"""A MAVLink kinematic multicopter simulator that stands in for PX4 autopilots.

``SimServer(SimConfig(count=N, base_port=...))`` runs N vehicles in-process (start/stop
or a ``with`` block); ``columba sim spawn`` runs it from the command line.  Its links can
be impaired (``SimConfig(link=LinkImpairment.of(Impairment(loss=0.2)))``, see
:mod:`columba.vehicle_sim.impairment`).
"""

from columba.gcs.mavlink.modes import FlightMode
from columba.vehicle_sim.config import Blackout, ConfigError, Impairment, LinkImpairment, SimConfig, VehicleLimits
from columba.vehicle_sim.server import SimServer, VehicleState

__all__ = ["Blackout", "ConfigError", "FlightMode", "Impairment", "LinkImpairment", "SimConfig", "SimServer",
           "VehicleLimits", "VehicleState"]
