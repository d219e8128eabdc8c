"""``fgslam run``: the estimator online on a driver, split by job.

- :mod:`~fgslam.online.pipeline`: :class:`Pipeline`, the orchestration (driver, camera and estimator threads;
  the step results to the pose sinks and the viewer; the status line; the metrics and the RUN folder at the end);
- :mod:`~fgslam.online.queues`: the estimator's input queues (sensors never dropped, frames drop-oldest) and the
  latency histogram;
- :mod:`~fgslam.online.recorder`: the ``RUN/log`` writer process (a full disk stops the recording, not the run);
- :mod:`~fgslam.online.faults`: the fault watch (vehicle silent, video stalled);
- :mod:`~fgslam.online.sinks`: the pose sinks (``write(pose)``, ``close()``; ``send_pose`` to the autopilot; a
  ROS 2 bag through :class:`QueuedSink`).

The RUN folder's files are written by :class:`~fgslam.io.run_folder.RunFolder` (shared with ``fgslam replay``);
the viewer protocol is :class:`~fgslam.viz.viewer.Viewer`.
"""

from __future__ import annotations

from fgslam.online.pipeline import Pipeline
from fgslam.online.queues import FRAME_QUEUE_SIZE, SENSOR_QUEUE_SIZE, FrameQueue, LatencyHistogram
from fgslam.online.sinks import DriverPoseSink, MapSink, PoseSink, QueuedSink

__all__ = ["FRAME_QUEUE_SIZE", "SENSOR_QUEUE_SIZE", "DriverPoseSink", "FrameQueue", "LatencyHistogram", "MapSink",
           "Pipeline", "PoseSink", "QueuedSink"]
