"""The highway-env backend: the only package that imports ``highway_env`` (lazily, on ``start``).

* :class:`HighwaySimulator` -- the :class:`pamerge.sim.Simulator` protocol on highway-env's road and
  vehicle classes, mirroring :class:`pamerge.sumo.SumoSimulator` (geometry, departures, arrivals,
  collisions, IDM parameters, fuel).
* :func:`fuel_mg_per_s` -- SUMO's default HBEFA4 fuel model (PC_petrol_Euro-4), vectorised numpy.
* :mod:`pamerge.highway.traffic_rules` -- leaders, right of way at the merge and insertion checks.

Importing this package imports neither highway-env nor pygame.
"""

from pamerge.highway.fuel import fuel_mg_per_s
from pamerge.highway.simulator import HighwaySimulator

__all__ = ["HighwaySimulator", "fuel_mg_per_s"]
