"""The rerun view of a run: live (online pipeline, replay) and recorded (``.rrd``).

:class:`RerunView` logs, on the rerun timeline :data:`TIMELINE` (the measurement time ``t_ns``, shown in
seconds):

- ``world/camera``: the camera at each frame (fused pose at capture x ``T_body_cam``, a ``Pinhole``) with
  ``world/camera/image`` (JPEG, every ``image_every``-th frame), ``world/camera/tracks`` (the front-end's
  tracks, green = landmarks, yellow = not yet mapped, raw pixels), ``world/camera/motion`` (each track's motion
  since the previous frame) and ``world/camera/target`` (the moving target's outline when detected); with
  ``overlay=True`` the image has them drawn in by :func:`fgslam.frontend.overlay.draw_tracks` instead;
  ``log/tracking``: the tracking state when it changes;
- ``world/body``: the fused pose; ``world/fused/path/<k>``, ``world/navdata/path/<k>``: the fused path and the
  navdata-only dead reckoning, in segments of ``path_segment_s`` (each segment logged once, so the recording
  grows linearly); ``world/visual/<k>``: the front-end's PnP body positions;
- ``world/landmarks`` and ``world/keyframes/path`` (the smoothed keyframes), re-logged at keyframes at most
  every ``landmarks_every_s``; ``world/keyframes/<i>``: a camera frustum per keyframe as it is created;
- ``world/covariance``: the latest keyframe's position covariance as a 3-sigma ellipsoid (world frame), at
  most every ``covariance_every_s``; ``plots/sigma_m/{x,y,z}`` its 1-sigma values;
- ``plots/{x,y,z}/<name>``: position time series of every path; ``plots/frontend/*``: tracks, observations;
  ``log/keyframes``: a text line per keyframe.

Modes (:class:`~fgslam.viz.RerunMode`): ``save`` writes an ``.rrd`` file, ``spawn`` starts a viewer and
streams to it, ``serve`` starts a gRPC server (plus the web viewer when ``web``) that viewers connect to.

It is a :class:`~fgslam.viz.viewer.Viewer`: ``step(m, step, estimate)`` after each measurement (the pipeline's
and ``run_estimator``'s call) reads the :class:`~fgslam.backend.step.StepResult` (fused pose, frame result) and,
at keyframes, the estimator's query methods (landmarks, keyframes, covariance, pose at a time, camera mount);
``close()`` at the end. :meth:`log_trajectory` adds a finished trajectory (compare, ground truth).
rerun is imported when a view is created, never at module import.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fgslam.errors import FgslamError
from fgslam.types import Measurement, PoseEstimate, Sensor, Trajectory

if TYPE_CHECKING:
    from fgslam.backend.step import StepResult
    from fgslam.frontend.frontend import FrameResult
    from fgslam.viz.viewer import ViewerQueries

log = logging.getLogger(__name__)

TIMELINE = "t"
MODES = ("save", "spawn", "serve")

COLOURS: dict[str, tuple[int, int, int]] = {
    "fused": (255, 160, 0), "navdata": (220, 40, 40), "visual": (40, 120, 255), "groundtruth": (0, 190, 0),
    "keyframes": (255, 230, 0), "landmarks": (200, 200, 200), "covariance": (255, 0, 255),
}
# colours of further trajectories (compare methods), in order
PALETTE = [(255, 160, 0), (40, 120, 255), (160, 60, 220), (0, 170, 170), (220, 40, 40), (120, 120, 120),
           (255, 90, 160), (140, 90, 40)]


class ViewerError(FgslamError):
    """The rerun view cannot start or write (rerun missing, no viewer, unwritable path)."""


def _import_rerun() -> Any:
    try:
        import rerun as rr
    except ImportError as exc:  # pragma: no cover - rerun-sdk is a dependency
        raise ViewerError(f"the rerun view needs the rerun-sdk package ({exc})") from exc
    return rr


def _ns(t_ns: int | np.ndarray) -> Any:
    """A stamp (a scalar ``timedelta64``) or stamps (an array) in ns, for rerun's duration timeline."""
    if np.ndim(t_ns) == 0:
        return np.timedelta64(int(t_ns), "ns")
    return np.asarray(t_ns, dtype=np.int64).astype("timedelta64[ns]")


class _Path:
    """A growing path logged in segments (each segment once) plus its x, y, z time series."""

    def __init__(self, name: str, colour: tuple[int, int, int], segment_s: float, entity: str) -> None:
        self.name, self.colour, self.segment_ns, self.entity = name, colour, int(segment_s * 1e9), entity
        self.t: list[int] = []
        self.p: list[np.ndarray] = []
        self.last: np.ndarray | None = None
        self.k = 0
        self.n = 0

    def add(self, view: RerunView, t_ns: int, p: np.ndarray) -> None:
        self.t.append(int(t_ns))
        self.p.append(np.asarray(p, dtype=float))
        self.n += 1
        if self.t[-1] - self.t[0] >= self.segment_ns:
            self.flush(view)

    def flush(self, view: RerunView) -> None:
        if not self.t:
            return
        rr, rec = view.rr, view.rec
        pts = np.asarray(self.p, dtype=np.float32)
        strip = pts if self.last is None else np.vstack([self.last[None].astype(np.float32), pts])
        rec.set_time(TIMELINE, duration=_ns(self.t[-1]))  # when the segment is complete: causal in the viewer
        if len(strip) >= 2:
            rec.log(f"{self.entity}/{self.k}", rr.LineStrips3D([strip], colors=[self.colour], radii=0.005))
        else:
            rec.log(f"{self.entity}/{self.k}", rr.Points3D(strip, colors=[self.colour], radii=0.01))
        index = [rr.TimeColumn(TIMELINE, duration=_ns(np.asarray(self.t)))]
        for axis, name in enumerate("xyz"):
            rec.send_columns(f"plots/{name}/{self.name}", indexes=index,
                             columns=rr.Scalars.columns(scalars=pts[:, axis].astype(np.float64)))
        self.last = pts[-1]
        self.k += 1
        self.t, self.p = [], []


def _rot_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` (as :func:`fgslam.geometry.rot_from_euler`, without its per-call cost)."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), \
        math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


class _NavdataDeadReckoning:
    """Incremental :func:`fgslam.backend.dead_reckoning.integrate_navdata`: trapezoidal body velocities rotated by
    the navdata attitude; z is the navdata altitude."""

    def __init__(self) -> None:
        self.t_ns: int | None = None
        self.v_world: np.ndarray | None = None
        self.p = np.zeros(3)

    def add(self, t_ns: int, d: Any) -> np.ndarray | None:
        vals = (d.vx_mps, d.vy_mps, d.vz_mps, d.roll_rad, d.pitch_rad, d.yaw_rad, d.altitude_m)
        if not all(math.isfinite(v) for v in vals) or (self.t_ns is not None and t_ns <= self.t_ns):
            return None
        v = _rot_zyx(d.roll_rad, d.pitch_rad, d.yaw_rad) @ np.array(vals[:3])
        if self.t_ns is not None and self.v_world is not None:
            self.p[:2] += 0.5 * (v[:2] + self.v_world[:2]) * (t_ns - self.t_ns) / 1e9
        self.p[2] = d.altitude_m
        self.t_ns, self.v_world = t_ns, v
        return self.p.copy()


def covariance_ellipsoid(R_world_body: np.ndarray, cov6: np.ndarray, n_sigma: float = 3.0
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The position part of a GTSAM ``[rot, trans]`` 6x6 pose covariance (translation in the body frame) as a
    world-frame ellipsoid: ``(half_sizes_m (3,), quat_xyzw (4,), sigma_world_m (3,))`` with ``n_sigma``
    half sizes and the 1-sigma standard deviations along world x, y, z."""
    from fgslam.geometry import quat_wxyz_from_rot

    C = R_world_body @ np.asarray(cov6, dtype=float)[3:, 3:] @ R_world_body.T
    C = 0.5 * (C + C.T)
    w, V = np.linalg.eigh(C)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    q = quat_wxyz_from_rot(V)
    return n_sigma * np.sqrt(np.clip(w, 0.0, None)), np.array([q[1], q[2], q[3], q[0]]), np.sqrt(np.diag(C))


class RerunView:
    """A rerun recording of a run (see the module docstring). ``mode`` is ``save`` (``path`` required),
    ``spawn`` or ``serve``; ``image_every`` logs every n-th frame's image (the tracks and poses of every frame
    are logged); ``jpeg_quality`` of the logged images; ``overlay`` draws the tracks into the image
    (:func:`~fgslam.frontend.overlay.draw_tracks`, about 10 ms a frame) instead of logging them as points.
    The covariance costs one iSAM2 marginal (tens of ms), hence ``covariance_every_s``."""

    def __init__(self, mode: str, path: str | Path | None = None, *, application_id: str = "fgslam",
                 image_every: int = 2, jpeg_quality: int = 75, overlay: bool = False,
                 landmarks_every_s: float = 1.0, covariance_every_s: float = 2.0, path_segment_s: float = 0.5,
                 pose_every_s: float = 1 / 30,
                 grpc_port: int | None = None, web: bool = True) -> None:
        if mode not in MODES:
            raise ViewerError(f"unknown rerun mode {mode!r} (known: {', '.join(MODES)})")
        if image_every < 1:
            raise ViewerError(f"image_every must be >= 1, got {image_every}")
        self.rr = rr = _import_rerun()
        self.mode = mode
        self.path = Path(path) if path is not None else None
        self.url: str | None = None
        self.image_every = image_every
        self.jpeg_quality = int(jpeg_quality)
        self.overlay = overlay
        self.landmarks_every_ns = int(landmarks_every_s * 1e9)
        self.covariance_every_ns = int(covariance_every_s * 1e9)
        self.pose_every_ns = int(pose_every_s * 1e9)
        self.rec = rr.RecordingStream(application_id)
        self._open(mode, grpc_port, web)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._fused = _Path("fused", COLOURS["fused"], path_segment_s, "world/fused/path")
        self._navdata = _Path("navdata", COLOURS["navdata"], path_segment_s, "world/navdata/path")
        self._visual = _Path("visual", COLOURS["visual"], path_segment_s, "world/visual")
        self._dead_reckoning = _NavdataDeadReckoning()
        self._camera_logged = False
        self._prev_ids = np.zeros(0, dtype=np.int64)
        self._prev_uv = np.zeros((0, 2), dtype=np.float32)
        self._target_shown = False
        self._state: Any = None
        self._frames_seen = 0
        self._last_pose_t: int | None = None
        self._last_landmarks_t: int | None = None
        self._last_covariance_t: int | None = None
        self._keyframes_logged: set[int] = set()
        self._trajectories = 0
        self.closed = False
        # cost of the view itself (wall time inside its calls)
        self.frame_ms: list[float] = []
        self.total_s = 0.0
        self.cpu_s = 0.0  # CPU time of the calling thread (not inflated by other processes on a loaded machine)
        self.calls = 0
        self.errors = 0

    # -- sinks -------------------------------------------------------------------------------------------
    def _open(self, mode: str, grpc_port: int | None, web: bool) -> None:
        rr = self.rr
        try:
            if mode == "save":
                if self.path is None:
                    raise ViewerError("rerun save mode needs a path")
                try:
                    self.path.parent.mkdir(parents=True, exist_ok=True)
                    with self.path.open("ab"):
                        pass
                except OSError as exc:
                    raise ViewerError(f"{self.path}: cannot write the recording ({exc.strerror or exc})") from exc
                self.rec.save(str(self.path))
            elif mode == "spawn":
                import shutil

                if shutil.which("rerun") is None:
                    raise ViewerError("rerun spawn: no 'rerun' viewer executable on PATH "
                                      "(pip install rerun-sdk, or use --rerun save)")
                if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                             or os.environ.get("WAYLAND_DISPLAY")):
                    raise ViewerError("rerun spawn: no display (DISPLAY / WAYLAND_DISPLAY unset) for the viewer; "
                                      "use --rerun save (then 'rerun RUN/recording.rrd') or --rerun serve")
                self.rec.spawn()
            else:
                # rerun >= 0.47 renamed serve_grpc to serve_relay (the old name warns); same arguments
                serve = getattr(self.rec, "serve_relay", None) or self.rec.serve_grpc
                self.url = serve(grpc_port=grpc_port) if grpc_port else serve()
                if web:
                    rr.serve_web_viewer(connect_to=self.url, open_browser=False)
        except ViewerError:
            raise
        except Exception as exc:  # rerun raises its own (Rust-side) error types
            raise ViewerError(f"rerun {mode}: {type(exc).__name__}: {exc}") from exc

    # -- the live part -----------------------------------------------------------------------------------
    def step(self, m: Measurement, step: StepResult, estimate: ViewerQueries) -> None:
        """The :class:`~fgslam.viz.viewer.Viewer` call after each measurement: a fused pose goes to the path (and
        the body transform at ``pose_every_s``); navdata feeds the navdata-only path; a frame the front-end
        processed logs the image, tracks, visual pose, and at keyframes the frustum, landmarks and covariance."""
        t0, c0 = time.perf_counter(), time.thread_time()
        if step.pose is not None:
            self._write_pose(step.pose)
        try:
            if m.sensor is Sensor.NAVDATA:
                p = self._dead_reckoning.add(m.t_ns, m.data)
                if p is not None:
                    self._navdata.add(self, m.t_ns, p)
            elif step.frame is not None:
                # the frame's own time and image: with frontend.process they are the previous image's, not m's
                image = step.frame_image if step.frame_image is not None else getattr(m.data, "image", None)
                self._on_frame(step.frame.t_ns, image, step.frame, estimate)
                self.frame_ms.append(1e3 * (time.perf_counter() - t0))
        except Exception as exc:  # noqa: BLE001 - the view must never stop the estimator
            self._failed(m.sensor.value, exc)
        self._spent(t0, c0)

    def _write_pose(self, pose: PoseEstimate) -> None:
        """A fused pose (one per navdata sample): the path, and the body transform at ``pose_every_s``."""
        try:
            T = np.asarray(pose.T_world_body, dtype=float)
            self._fused.add(self, pose.t_ns, T[:3, 3])
            if self._last_pose_t is None or pose.t_ns - self._last_pose_t >= self.pose_every_ns:
                self._last_pose_t = pose.t_ns
                self.rec.set_time(TIMELINE, duration=_ns(pose.t_ns))
                self.rec.log("world/body", self.rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        except Exception as exc:  # noqa: BLE001 - the view must never stop the estimator
            self._failed("pose", exc)

    def _failed(self, what: str, exc: Exception) -> None:
        """A logging error: counted, the first few logged; the run goes on without that item."""
        self.errors += 1
        if self.errors <= 3:
            log.warning("rerun view: %s not logged: %s: %s", what, type(exc).__name__, exc)

    def _spent(self, t0: float, c0: float) -> None:
        self.total_s += time.perf_counter() - t0
        self.cpu_s += time.thread_time() - c0
        self.calls += 1

    def _log_image(self, image: np.ndarray, fr: Any) -> None:
        """The frame as a JPEG: raw (the tracks are logged as points over it) or, with ``overlay``, with the
        tracks, target and state drawn in by :func:`fgslam.frontend.overlay.draw_tracks`."""
        import cv2

        if self.overlay:
            from fgslam.frontend.overlay import draw_tracks

            prev = {int(i): uv for i, uv in zip(self._prev_ids, self._prev_uv, strict=True)}
            image = draw_tracks(image, fr, prev)
        ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if ok:  # a numpy buffer: rerun copies it ~100x faster than bytes
            self.rec.log("world/camera/image", self.rr.EncodedImage(contents=jpg.reshape(-1), media_type="image/jpeg"))

    def _log_tracks(self, fr: Any) -> None:
        """Every frame: the tracks as points (green: landmarks, yellow: not yet mapped), their motion since the
        previous frame, the target outline (cleared when it is lost) and the tracking state when it changes."""
        rr, rec = self.rr, self.rec
        ids = np.asarray(fr.track_ids, dtype=np.int64)
        uv = np.asarray(fr.tracks_uv_px, dtype=np.float32).reshape(-1, 2)
        if not self.overlay:
            mapped = np.isin(ids, np.asarray(fr.obs_ids, dtype=np.int64))
            colours = np.where(mapped[:, None], np.array([[0, 220, 0]], np.uint8), np.array([[220, 220, 0]], np.uint8))
            rec.log("world/camera/tracks", rr.Points2D(uv, colors=colours, radii=2.0))
            _, i_now, i_prev = np.intersect1d(ids, self._prev_ids, assume_unique=True, return_indices=True)
            origins = self._prev_uv[i_prev]
            rec.log("world/camera/motion", rr.Arrows2D(origins=origins, vectors=uv[i_now] - origins,
                                                       colors=[(0, 120, 255)], radii=0.8))
            if fr.target is not None:
                c = np.asarray(fr.target.corners_px, dtype=np.float32)
                rec.log("world/camera/target", rr.LineStrips2D([np.vstack([c, c[:1]])], colors=[(255, 0, 255)],
                                                               radii=1.5))
                self._target_shown = True
            elif self._target_shown:
                rec.log("world/camera/target", rr.Clear(recursive=False))
                self._target_shown = False
        self._prev_ids, self._prev_uv = ids, uv
        if fr.state != self._state:
            self._state = fr.state
            rec.log("log/tracking", rr.TextLog(f"tracking {fr.state.value}"))

    def _on_frame(self, t_ns: int, image: np.ndarray | None, fr: FrameResult, estimate: ViewerQueries) -> None:
        rr, rec = self.rr, self.rec
        mount = estimate.camera_mount()
        if mount is None:
            return  # a frame without a camera model (cannot happen: the front-end needs one)
        camera, T_bc = mount
        rec.set_time(TIMELINE, duration=_ns(t_ns))
        if not self._camera_logged:
            self._K = np.asarray(camera.K, dtype=float)
            self._size = (int(camera.width), int(camera.height))
            rec.log("world/camera", rr.Pinhole(image_from_camera=self._K, width=self._size[0], height=self._size[1],
                                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3),
                    static=True)
            self._camera_logged = True
        T_wb = estimate.pose_at(t_ns)  # after the step: a keyframe's re-anchored pose
        if T_wb is not None:
            T_wc = T_wb @ T_bc
            rec.log("world/camera", rr.Transform3D(translation=T_wc[:3, 3], mat3x3=T_wc[:3, :3]))
        if image is not None and self._frames_seen % self.image_every == 0:
            self._log_image(image, fr)
        self._log_tracks(fr)
        self._frames_seen += 1
        rec.log("plots/frontend/tracks", rr.Scalars(float(len(fr.track_ids))))
        rec.log("plots/frontend/observations", rr.Scalars(float(len(fr.obs_ids))))
        if fr.pose is not None:
            self._visual.add(self, t_ns, np.asarray(fr.pose.T_world_body)[:3, 3])
        if fr.is_keyframe:
            self._on_keyframe(t_ns, fr, estimate, T_wb, T_bc)

    def _on_keyframe(self, t_ns: int, fr: FrameResult, estimate: ViewerQueries, T_wb: np.ndarray | None,
                     T_bc: np.ndarray) -> None:
        rr, rec = self.rr, self.rec
        index = fr.keyframe_index if fr.keyframe_index is not None else len(self._keyframes_logged)
        if T_wb is not None and index not in self._keyframes_logged:
            self._keyframes_logged.add(index)
            T_wc = T_wb @ T_bc
            entity = f"world/keyframes/{int(index)}"
            rec.log(entity, rr.Transform3D(translation=T_wc[:3, 3], mat3x3=T_wc[:3, :3]))
            if self._camera_logged:
                rec.log(entity, rr.Pinhole(image_from_camera=self._K, width=self._size[0], height=self._size[1],
                                           camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1,
                                           color=COLOURS["keyframes"]))
            rec.log("log/keyframes", rr.TextLog(f"keyframe {index} ({fr.keyframe_reason or '-'}): "
                                                f"{len(fr.obs_ids)} observations, state {fr.state.value}"))
        if self._last_landmarks_t is None or t_ns - self._last_landmarks_t >= self.landmarks_every_ns:
            self._last_landmarks_t = t_ns
            lms = estimate.landmarks()
            if lms:
                pts = np.asarray(list(lms.values()), dtype=np.float32).reshape(-1, 3)
                rec.log("world/landmarks", rr.Points3D(pts, colors=[COLOURS["landmarks"]], radii=0.008))
            kfs = estimate.keyframes()
            if len(kfs) >= 2:
                rec.log("world/keyframes/path", rr.LineStrips3D([kfs.positions_m.astype(np.float32)],
                                                                colors=[COLOURS["keyframes"]], radii=0.004))
        if self._last_covariance_t is None or t_ns - self._last_covariance_t >= self.covariance_every_ns:
            self._last_covariance_t = t_ns
            self._log_covariance(estimate)

    def _log_covariance(self, estimate: ViewerQueries) -> None:
        from fgslam.geometry import rot_from_quat_wxyz

        cov = estimate.marginal_covariance()
        kfs = estimate.keyframes()
        if cov is None or len(kfs) == 0:
            return
        R = rot_from_quat_wxyz(kfs.quats_wxyz[-1])
        half, q_xyzw, sigma = covariance_ellipsoid(R, cov)
        rr = self.rr
        self.rec.log("world/covariance", rr.Ellipsoids3D(centers=[kfs.positions_m[-1]], half_sizes=[half],
                                                         quaternions=[rr.Quaternion(xyzw=q_xyzw)],
                                                         colors=[COLOURS["covariance"]], line_radii=0.002))
        for name, s in zip("xyz", sigma, strict=True):
            self.rec.log(f"plots/sigma_m/{name}", rr.Scalars(float(s)))

    # -- the recorded part -------------------------------------------------------------------------------
    def log_trajectory(self, name: str, traj: Trajectory, colour: tuple[int, int, int] | None = None) -> None:
        """A finished trajectory: the whole path (static), its moving position and its x, y, z series."""
        if len(traj) == 0:
            return
        rr, rec = self.rr, self.rec
        if colour is None:
            colour = COLOURS.get(name, PALETTE[self._trajectories % len(PALETTE)])
        self._trajectories += 1
        pts = traj.positions_m.astype(np.float32)
        rec.log(f"world/trajectories/{name}/path", rr.LineStrips3D([pts], colors=[colour], radii=0.005),
                static=True)
        index = [rr.TimeColumn(TIMELINE, duration=_ns(traj.t_ns))]
        rec.send_columns(f"world/trajectories/{name}/position", indexes=index,
                         columns=rr.Points3D.columns(positions=pts, colors=np.tile(np.array(colour, np.uint8),
                                                                                   (len(pts), 1)),
                                                     radii=np.full(len(pts), 0.03, np.float32)))
        for axis, a in enumerate("xyz"):
            rec.send_columns(f"plots/{a}/{name}", indexes=index,
                             columns=rr.Scalars.columns(scalars=traj.positions_m[:, axis].astype(np.float64)))

    # -- the end -----------------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """The view's own cost: wall time in its calls, per processed frame and per call."""
        frames = len(self.frame_ms)
        return {"view_frames": frames, "view_wall_s": self.total_s, "view_calls": self.calls,
                "view_errors": self.errors,
                "view_ms_per_frame": 1e3 * self.total_s / frames if frames else None,
                "view_cpu_ms_per_frame": 1e3 * self.cpu_s / frames if frames else None,
                "view_frame_call_ms_p50": float(np.percentile(self.frame_ms, 50)) if frames else None,
                "view_frame_call_ms_p95": float(np.percentile(self.frame_ms, 95)) if frames else None}

    def close(self) -> None:
        """Flush the open path segments and the recording (a ``serve`` view keeps serving until exit)."""
        if self.closed:
            return
        self.closed = True
        for p in (self._fused, self._navdata, self._visual):
            p.flush(self)
        try:
            self.rec.flush()
            if self.mode == "save":
                self.rec.disconnect()
        except Exception as exc:  # rerun's own error types
            raise ViewerError(f"rerun {self.mode}: cannot flush the recording ({exc})") from exc
        if self.mode == "save" and self.path is not None and (not self.path.is_file()
                                                              or self.path.stat().st_size == 0):
            raise ViewerError(f"{self.path}: the recording was not written")


def open_view(mode: str, folder: str | Path, **options: Any) -> RerunView:
    """The view of a command's ``--rerun MODE``: ``save`` writes ``folder/recording.rrd``."""
    from fgslam.viz import RECORDING_FILE

    return RerunView(str(mode), Path(folder) / RECORDING_FILE if str(mode) == "save" else None, **options)


# the replay methods whose every measurement the view sees live (fgslam.backend.run.replay's viewer)
LIVE_METHODS = ("isam2", "fixed-lag")


def log_replay(view: RerunView, log: str | Path, method: str, trajectory: Trajectory | None) -> None:
    """After a replay: the ground truth, and for a method the view did not follow live, its trajectory and the
    navdata dead reckoning."""
    from fgslam.io.logformat import LogReader

    reader = LogReader(log, load_images=False)
    gt = reader.ground_truth()
    if gt is not None:
        view.log_trajectory("groundtruth", gt)
    if method in LIVE_METHODS:
        return
    if trajectory is not None:
        view.log_trajectory(method, trajectory)
    if method != "navdata" and Sensor.NAVDATA in reader.streams:
        from fgslam.backend.dead_reckoning import integrate_navdata
        from fgslam.io.tum import trajectory_from_poses

        t = reader.times(Sensor.NAVDATA)
        if len(t):
            p = integrate_navdata(t, reader.values(Sensor.NAVDATA))
            T = np.repeat(np.eye(4)[None], len(t), axis=0)
            T[:, :3, 3] = p
            view.log_trajectory("navdata", trajectory_from_poses(t.tolist(), list(T), name="navdata"))


def log_compare(view: RerunView, trajectories: dict[str, Trajectory], ground_truth: Trajectory | None) -> None:
    """A comparison: every method's trajectory and the ground truth in one recording."""
    for name, traj in trajectories.items():
        view.log_trajectory(name, traj)
    if ground_truth is not None:
        view.log_trajectory("groundtruth", ground_truth)


def serve_until_interrupted(view: RerunView, say: Any = print) -> None:
    """Keep a ``serve`` view's server alive until Ctrl-C (its data lives in this process)."""
    import signal
    import threading

    if view.mode != "serve":
        return
    say(f"rerun: serving at {view.url} (open it with: rerun --connect {view.url}); Ctrl-C or SIGTERM to stop")
    stop = threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    say("rerun: stopped serving")


def _chunks(p: Path) -> Any:
    """The chunks of an ``.rrd``; one without a footer (a stream cut off, e.g. saved from a server) is scanned."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(p)
        try:
            return reader.store().stream()
        except RuntimeError as exc:
            if "footer" not in str(exc):
                raise
            return reader.stream().collect().stream()


def read_recording(path: str | Path) -> dict[str, dict[str, Any]]:
    """What an ``.rrd`` holds, read back with rerun's chunk reader: ``{entity: {"rows": n, "static": bool,
    "columns": [...], "timelines": [...]}}``; :class:`ViewerError` if it is not a readable recording."""
    _import_rerun()
    p = Path(path)
    if not p.is_file():
        raise ViewerError(f"{p}: no such recording")
    try:
        out: dict[str, dict[str, Any]] = {}
        for ch in _chunks(p):
            e = out.setdefault(str(ch.entity_path), {"rows": 0, "static": True, "columns": set(), "timelines": set()})
            e["rows"] += int(ch.num_rows)
            e["static"] = e["static"] and bool(ch.is_static)
            e["columns"].update(ch.to_record_batch().schema.names)
            e["timelines"].update(ch.timeline_names)
    except Exception as exc:  # rerun's decoder errors
        raise ViewerError(f"{p}: not a readable rerun recording ({type(exc).__name__}: {exc})") from exc
    for e in out.values():
        e["columns"] = sorted(e["columns"])
        e["timelines"] = sorted(e["timelines"])
    return out


def recording_rows(path: str | Path, prefix: str = "") -> dict[str, list[tuple[int | None, dict[str, Any]]]]:
    """Every logged row of the entities under ``prefix`` read back from an ``.rrd``: ``{entity: [(t_ns or None
    for static data, {component: python value}), ...]}`` in time order (components as ``Archetype:field``)."""
    _import_rerun()
    import pyarrow as pa

    p = Path(path)
    if not p.is_file():
        raise ViewerError(f"{p}: no such recording")
    out: dict[str, list[tuple[int | None, dict[str, Any]]]] = {}
    try:
        for ch in _chunks(p):
            entity = str(ch.entity_path)
            if not entity.startswith(prefix):
                continue
            rb = ch.to_record_batch()
            names = [n for n in rb.schema.names if ":" in n]
            times = (rb.column(TIMELINE).cast(pa.int64()).to_pylist() if TIMELINE in rb.schema.names
                     else [None] * rb.num_rows)
            cols = {n: rb.column(n).to_pylist() for n in names}
            rows = out.setdefault(entity, [])
            for i in range(rb.num_rows):
                rows.append((times[i], {n: cols[n][i] for n in names if cols[n][i] is not None}))
    except Exception as exc:  # rerun's decoder errors
        raise ViewerError(f"{p}: not a readable rerun recording ({type(exc).__name__}: {exc})") from exc
    for rows in out.values():
        rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return out


__all__ = ["LIVE_METHODS", "MODES", "TIMELINE", "RerunView", "ViewerError", "covariance_ellipsoid", "log_compare",
           "log_replay", "open_view", "read_recording", "recording_rows", "serve_until_interrupted"]
