"""The highway-env backend: the only package that imports ``highway_env`` (lazily, on ``start``).

* :class:`HighwaySimulator` -- the :class:`pamerge.sim.Simulator` protocol on highway-env's road and
  vehicle classes, mirroring :class:`pamerge.sumo.SumoSimulator` (geometry, departures, arrivals,
  collisions, IDM parameters, fuel).
* :class:`NativeHighwaySimulator` -- the same protocol with highway-env's own behaviour
  (``backend="highway-native"``): its bicycle-model kinematics and lane-keeping steering, its IDM at a
  merge built like ``merge-v0``, its collision handling, and a departure rule of its own.
* :func:`fuel_mg_per_s` -- SUMO's default HBEFA4 fuel model (PC_petrol_Euro-4), vectorised numpy.
* :mod:`pamerge.highway.traffic_rules` -- leaders, right of way at the merge and insertion checks.

Importing this package imports neither highway-env nor pygame.
"""

from pamerge.highway.fuel import fuel_mg_per_s
from pamerge.highway.native import NativeHighwaySimulator
from pamerge.highway.simulator import HighwaySimulator

__all__ = ["HighwaySimulator", "NativeHighwaySimulator", "fuel_mg_per_s"]
