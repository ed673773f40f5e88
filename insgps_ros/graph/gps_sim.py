"""ROS-free logic of ``gps_sim_node``: a scenario's GNSS fixes, released by time.

Valid fixes carry ``STATUS_FIX`` and the receiver's reported ENU covariance
(``COVARIANCE_TYPE_DIAGONAL_KNOWN``); epochs in an outage or without a fix are
published as ``STATUS_NO_FIX`` with NaN position, as receivers do. When the
scenario's receiver gives Doppler velocities (``gnss.velocity_sigma > 0``),
:meth:`GpsSimComponent.velocities_until` releases them, on the valid epochs only.
"""

from __future__ import annotations

import math

import numpy as np

from insgps_ros.graph.types import (
    COVARIANCE_TYPE_DIAGONAL_KNOWN,
    COVARIANCE_TYPE_UNKNOWN,
    SERVICE_GPS,
    STATUS_FIX,
    STATUS_NO_FIX,
    GnssFix,
    GnssVelocity,
)
from insgps_ros.sim.scenario import SimulatedRun

#: Frame of /gps/fix: the antenna.
GNSS_FRAME = "gnss_link"


class GpsSimComponent:
    """Publishes a simulated run's GNSS fixes.

    Parameters
    ----------
    run : SimulatedRun
    t0 : float
        Stamp of scenario time zero, s.
    """

    def __init__(self, run: SimulatedRun, t0: float = 0.0) -> None:
        self.run = run
        self.t0 = t0
        self._k = 0
        self._kv = 0

    @property
    def done(self) -> bool:
        """True when every fix has been released."""
        return self._k >= len(self.run.gnss.t)

    @property
    def has_velocity(self) -> bool:
        """True if the run's receiver gives velocities (``gnss.velocity_sigma > 0``)."""
        return self.run.gnss.v_enu is not None

    def velocities_until(self, t: float) -> list[GnssVelocity]:
        """Velocities (antenna, ENU, m/s, with covariance) stamped up to ``t`` and not yet released.

        One per valid fix epoch, none inside outages or on NO_FIX epochs; empty
        when the receiver gives no velocity.
        """
        g = self.run.gnss
        out: list[GnssVelocity] = []
        if g.v_enu is None or g.v_cov_enu is None:
            return out
        while self._kv < len(g.t) and self.t0 + g.t[self._kv] <= t:
            k = self._kv
            if g.valid[k]:
                stamp = self.t0 + float(g.t[k])
                out.append(GnssVelocity(stamp, g.v_enu[k].copy(), g.v_cov_enu[k].copy(), GNSS_FRAME))
            self._kv += 1
        return out

    def until(self, t: float) -> list[GnssFix]:
        """Fixes stamped up to ``t`` and not yet released."""
        out = []
        g = self.run.gnss
        while self._k < len(g.t) and self.t0 + g.t[self._k] <= t:
            k = self._k
            stamp = self.t0 + float(g.t[k])
            if g.valid[k]:
                out.append(
                    GnssFix(
                        stamp,
                        float(g.lat[k]),
                        float(g.lon[k]),
                        float(g.alt[k]),
                        g.cov_enu[k].copy(),
                        COVARIANCE_TYPE_DIAGONAL_KNOWN,
                        STATUS_FIX,
                        SERVICE_GPS,
                        GNSS_FRAME,
                    )
                )
            else:
                out.append(
                    GnssFix(
                        stamp,
                        math.nan,
                        math.nan,
                        math.nan,
                        np.zeros((3, 3)),
                        COVARIANCE_TYPE_UNKNOWN,
                        STATUS_NO_FIX,
                        SERVICE_GPS,
                        GNSS_FRAME,
                    )
                )
            self._k += 1
        return out
