"""The fault watch of an online run: the vehicle gone silent and the video stalled while navdata continues.

The sources mark each arrival (:meth:`FaultWatch.sensor_arrived`, :meth:`FaultWatch.frame_arrived`); the run's
main loop calls :meth:`FaultWatch.watch` about every 50 ms. Each fault is reported in the status line when it
starts and ends, and listed in ``metrics.json`` (``navdata_gaps``, ``video_stalls``: when, how long, how many
poses came meanwhile, and after a stall how long tracking took to re-attach); none ends the run by itself. (A
full disk is the recorder's fault: :mod:`fgslam.online.recorder`.)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fgslam.frontend.frontend import FrameResult

# no frame for this long while navdata keeps coming: the video is reported stalled
VIDEO_STALL_S = 1.0
# no sensor sample for this long: the vehicle is reported silent (the driver is reconnecting)
SENSORS_SILENT_S = 0.5
# stalls listed in the metrics (the count keeps going)
MAX_STALLS_LISTED = 100
# the tracking states that count as re-attached after a stall
REATTACHED_STATES = ("ok", "relocalised", "reinitialised")


class FaultWatch:
    """Silent sensors (:data:`SENSORS_SILENT_S`) and video stalls (:data:`VIDEO_STALL_S`); ``status`` gets a line
    at each start and end. Times in the records are seconds since ``t_start`` (``time.perf_counter``)."""

    def __init__(self, status: Callable[[str], None], t_start: float | None = None) -> None:
        self._status = status
        self.t_start = time.perf_counter() if t_start is None else t_start
        self._last_frame_arrival: float | None = None
        self._last_sensor_arrival: float | None = None
        self._stall: dict[str, Any] | None = None
        self._await_reattach: dict[str, Any] | None = None
        self._sensor_gap: dict[str, Any] | None = None
        self.video_stalls: list[dict[str, Any]] = []
        self.video_stall_count = 0
        self.sensor_gaps: list[dict[str, Any]] = []
        self.sensor_gap_count = 0

    def frame_arrived(self, arrival: float) -> None:
        self._last_frame_arrival = arrival

    def sensor_arrived(self, arrival: float) -> None:
        self._last_sensor_arrival = arrival

    def on_frame(self, fr: FrameResult) -> None:
        """A front-end result: after a stall, whether tracking has re-attached (and how long it took)."""
        rec = self._await_reattach
        if rec is None:
            return
        rec["frames_until_reattached"] = rec.get("frames_until_reattached", 0) + 1
        if fr.state.value in REATTACHED_STATES:
            rec["reattached_after_s"] = time.perf_counter() - rec["_resumed_wall"]
            rec["reattached_state"] = fr.state.value
            self._await_reattach = None

    def watch(self, now: float, outputs: int, final: bool = False) -> None:
        """Start or end a sensor gap or a video stall at ``now``; ``outputs``: the poses published so far.
        ``final``: the run is over, a gap or stall still open is closed (``ended_silent`` / ``ended_stalled``)."""
        # sensors silent: the vehicle went away (the driver is reconnecting) or the stream ended
        last_s = self._last_sensor_arrival
        if self._sensor_gap is None and last_s is not None and now - last_s > SENSORS_SILENT_S and not final:
            self._sensor_gap = {"start_s": last_s - self.t_start, "_last": last_s}
            self.sensor_gap_count += 1
            self._status(f"run: NAVDATA SILENT since {self._sensor_gap['start_s']:.1f} s (waiting for the vehicle)")
        elif self._sensor_gap is not None and last_s is not None and last_s > self._sensor_gap["_last"]:
            gap = self._sensor_gap
            gap["duration_s"] = last_s - gap.pop("_last")
            if len(self.sensor_gaps) < MAX_STALLS_LISTED:
                self.sensor_gaps.append(gap)
            self._sensor_gap = None
            self._status(f"run: navdata back after {gap['duration_s']:.1f} s")
        # video stalled while the sensors keep coming
        last_f = self._last_frame_arrival
        sensors_on = last_s is not None and now - last_s <= SENSORS_SILENT_S
        if self._stall is None and last_f is not None and now - last_f > VIDEO_STALL_S and sensors_on and not final:
            self._stall = {"start_s": last_f - self.t_start, "_last": last_f, "outputs_at_start": outputs}
            self.video_stall_count += 1
            self._status(f"run: VIDEO STALLED since {self._stall['start_s']:.1f} s (navdata continues)")
        elif self._stall is not None and last_f is not None and last_f > self._stall["_last"]:
            st = self._stall
            st["duration_s"] = last_f - st.pop("_last")
            st["outputs_during"] = outputs - st.pop("outputs_at_start")
            st["_resumed_wall"] = last_f
            if len(self.video_stalls) < MAX_STALLS_LISTED:
                self.video_stalls.append(st)
            self._await_reattach = st
            self._stall = None
            self._status(f"run: video back after {st['duration_s']:.1f} s")
        if final and self._sensor_gap is not None:
            gap = self._sensor_gap
            gap["duration_s"] = now - gap.pop("_last")
            gap["ended_silent"] = True
            if len(self.sensor_gaps) < MAX_STALLS_LISTED:
                self.sensor_gaps.append(gap)
            self._sensor_gap = None
        if final and self._stall is not None:
            st = self._stall
            st["duration_s"] = now - st.pop("_last")
            st["outputs_during"] = outputs - st.pop("outputs_at_start")
            st["ended_stalled"] = True
            if len(self.video_stalls) < MAX_STALLS_LISTED:
                self.video_stalls.append(st)
            self._stall = None

    # -- reporting ---------------------------------------------------------------------------------------
    def status_suffix(self, now: float) -> str:
        """The status line's part about open faults (empty while all is well)."""
        line = ""
        if self._sensor_gap is not None:
            line += f" | NAVDATA SILENT {now - self._sensor_gap['_last']:.1f} s"
        if self._stall is not None:
            line += f" | VIDEO STALLED {now - self._stall['_last']:.1f} s"
        return line

    def metrics(self) -> dict[str, Any]:
        """The faults' figures for ``metrics.json``."""
        return {"video_stall_count": self.video_stall_count,
                "video_stalls": [{k: v for k, v in st.items() if not k.startswith("_")} for st in self.video_stalls],
                "navdata_gap_count": self.sensor_gap_count, "navdata_gaps": self.sensor_gaps}


__all__ = ["MAX_STALLS_LISTED", "SENSORS_SILENT_S", "VIDEO_STALL_S", "FaultWatch"]
