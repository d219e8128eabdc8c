"""The climb of a take-off from the IMU, for navdata that reports no vertical velocity.

The AR.Drone 2.0 firmware's navdata (as ardrone_autonomy logs it) has vz = 0 and its sonar reads 0 below about
0.3 m: through the first ~0.7 s of a take-off nothing measures the height. The IMU's specific force does: with
the drone resting on the floor its vertical component is 1 g as this accelerometer reads it (9.12 m/s^2 on the
TU Delft flight: a scale or bias error), and a climb is the excess over that.

:class:`TakeOffClimb` is a three-phase detector-integrator:

- ``ground``: the drone is taken to rest; the median of the last ``window`` vertical specific forces is the 1 g
  reference (robust to the spikes of motors starting);
- ``climb``: when the median of the last ``detect`` samples exceeds the reference by ``threshold_mps2``, the climb is
  integrated from the first of them: ``a = g (f / f_ref - 1)`` (the reference's scale taken as the accelerometer's);
- ``done``: at the first plausible sonar height (the caller says so), after ``max_climb_s``, or when the vertical
  velocity turns negative; then the other measurements decide the height again. A vertical velocity that turns
  negative within ``false_start_s`` of the start was a transient (motors starting: on the TU Delft flight 0.4 s
  before lift-off): back to ``ground``.

On the TU Delft flight the integrated height stays within 1.2 cm of OptiTrack up to 0.3 m (docs/datasets.md).
"""

from __future__ import annotations

from collections import deque

import numpy as np

G_MPS2 = 9.80665


class TakeOffClimb:
    """Vertical velocity (world z, m/s) through a take-off, from the vertical specific force of the IMU."""

    def __init__(self, threshold_mps2: float = 0.4, detect: int = 10, window: int = 100,
                 max_climb_s: float = 3.0, false_start_s: float = 0.5) -> None:
        if threshold_mps2 <= 0 or detect < 1 or window <= detect:
            raise ValueError("TakeOffClimb: threshold_mps2 > 0, detect >= 1 and window > detect are required")
        self.threshold_mps2 = threshold_mps2
        self.detect = detect
        self.window = window
        self.max_climb_s = max_climb_s
        self.false_start_s = false_start_s
        self.false_starts = 0
        self.phase = "ground"
        self.reference_mps2: float | None = None
        self.t_start_ns: int | None = None
        self.vz_mps = 0.0
        self.height_m = 0.0
        self._buf: deque[tuple[int, float]] = deque(maxlen=window)
        self._t_last: int | None = None

    @property
    def climbing(self) -> bool:
        return self.phase == "climb"

    def add(self, t_ns: int, f_z_mps2: float) -> None:
        """One IMU sample: ``f_z_mps2`` is the specific force along world z (the body's rotated by roll/pitch)."""
        if self.phase == "done" or (self._t_last is not None and t_ns <= self._t_last):
            return
        if self.phase == "ground":
            self._buf.append((t_ns, f_z_mps2))
            self._t_last = t_ns
            if len(self._buf) < max(self.window // 2, self.detect + 1):
                return
            f = np.fromiter((v for _, v in self._buf), float, len(self._buf))
            ref = float(np.median(f[:-self.detect]))
            if float(np.median(f[-self.detect:])) - ref > self.threshold_mps2:
                self.phase = "climb"
                self.reference_mps2 = ref
                recent = list(self._buf)[-self.detect - 1:]
                self.t_start_ns = recent[1][0]
                self._t_last = recent[0][0]
                for t, v in recent[1:]:
                    self._integrate(t, v)
            return
        self._integrate(t_ns, f_z_mps2)
        assert self.t_start_ns is not None
        if self.vz_mps < 0.0 and (t_ns - self.t_start_ns) < self.false_start_s * 1e9:
            # a transient (the motors starting), not a climb: back on the ground
            self.phase, self.vz_mps, self.height_m, self.reference_mps2 = "ground", 0.0, 0.0, None
            self.false_starts += 1
            self._buf.append((t_ns, f_z_mps2))
        elif (t_ns - self.t_start_ns) > self.max_climb_s * 1e9 or self.vz_mps < 0.0:
            self.phase = "done"

    def _integrate(self, t_ns: int, f_z_mps2: float) -> None:
        assert self.reference_mps2 is not None and self._t_last is not None
        dt = min((t_ns - self._t_last) / 1e9, 0.05)
        self._t_last = t_ns
        a = G_MPS2 * (f_z_mps2 / self.reference_mps2 - 1.0)
        self.height_m += self.vz_mps * dt + 0.5 * a * dt * dt
        self.vz_mps += a * dt

    def end(self) -> None:
        """The sonar reads (or the climb is otherwise measured): the integration stops for good."""
        self.phase = "done"
