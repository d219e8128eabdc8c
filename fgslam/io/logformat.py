"""The fgslam log: a folder of plain files, EuRoC/ASL-like, that any tool can read without fgslam.

Layout (see ``docs/log-format.md``)::

    meta.yaml              format: fgslam-log, version: 1, camera, T_body_cam, rates_hz, streams, source, scenario,
                           target_image (optional)
    cam0/data.csv          t_ns,filename           images in cam0/data/ (PNG, 8-bit gray or BGR)
    navdata.csv            t_ns,vx_mps,vy_mps,vz_mps,roll_rad,pitch_rad,yaw_rad,altitude_m   (body FLU velocities)
    altitude.csv           t_ns,altitude_m         raw sonar range
    attitude.csv           t_ns,roll_rad,pitch_rad,yaw_rad
    imu0/data.csv          t_ns,wx_radps,wy_radps,wz_radps,ax_mps2,ay_mps2,az_mps2        (optional)
    groundtruth.csv        t_ns,px_m,py_m,pz_m,qw,qx,qy,qz  = T_world_body                  (optional)
    target.csv             t_ns,x_m,y_m,yaw_rad    pose of a moving target on the floor      (optional)
    target.png             the moving target's template picture, named by meta.yaml's target_image (optional)

:class:`LogWriter` writes one, :class:`LogReader` reads one (a :class:`~fgslam.drivers.base.Driver` that
replays every stream merged in time order). A missing or malformed file raises
:class:`~fgslam.errors.LogFormatError` naming the file and line; with ``strict=False`` bad rows are skipped
and recorded in :attr:`LogReader.problems` so nothing good is lost.
"""

from __future__ import annotations

import collections
import concurrent.futures
import csv
import logging
import math
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from fgslam.drivers.base import FileReplay
from fgslam.errors import LogFormatError, TrajectoryError
from fgslam.types import (
    Attitude,
    CameraFrame,
    CameraIntrinsics,
    GroundTruthPose,
    Imu,
    Measurement,
    Navdata,
    Sensor,
    SonarAltitude,
    Trajectory,
)

log = logging.getLogger(__name__)

# beside a log: the recording's own estimate (written by convert and augment, read by LogReader.reference)
REFERENCE_FILE = "reference.tum"

LOG_FORMAT = "fgslam-log"
LOG_VERSION = 1

# stream -> (file relative to the log folder, columns after t_ns, record type)
STREAM_FILES: dict[Sensor, str] = {
    Sensor.CAMERA: "cam0/data.csv",
    Sensor.NAVDATA: "navdata.csv",
    Sensor.ALTITUDE: "altitude.csv",
    Sensor.ATTITUDE: "attitude.csv",
    Sensor.IMU: "imu0/data.csv",
    Sensor.GROUND_TRUTH: "groundtruth.csv",
}
STREAM_COLUMNS: dict[Sensor, tuple[str, ...]] = {
    Sensor.CAMERA: ("filename",),
    Sensor.NAVDATA: ("vx_mps", "vy_mps", "vz_mps", "roll_rad", "pitch_rad", "yaw_rad", "altitude_m"),
    Sensor.ALTITUDE: ("altitude_m",),
    Sensor.ATTITUDE: ("roll_rad", "pitch_rad", "yaw_rad"),
    Sensor.IMU: ("wx_radps", "wy_radps", "wz_radps", "ax_mps2", "ay_mps2", "az_mps2"),
    Sensor.GROUND_TRUTH: ("px_m", "py_m", "pz_m", "qw", "qx", "qy", "qz"),
}
TARGET_FILE = "target.csv"
TARGET_COLUMNS = ("x_m", "y_m", "yaw_rad")
# the moving target's template picture as fgslam simulate writes it (meta.yaml's target_image names it)
TARGET_IMAGE_FILE = "target.png"
# images decoded ahead of the one in use, in a thread (a few frames: the decode is ~3 ms, a frame period 33 ms)
IMAGE_PREFETCH = 4
# Streams a log has when meta.yaml does not list its streams.
DEFAULT_STREAMS = (Sensor.CAMERA, Sensor.NAVDATA, Sensor.ALTITUDE, Sensor.ATTITUDE)


@dataclass
class LogMeta:
    """Contents of ``meta.yaml``."""

    camera: CameraIntrinsics | None = None
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    rates_hz: dict[str, float] = field(default_factory=dict)
    streams: tuple[Sensor, ...] = DEFAULT_STREAMS
    source: str = ""
    scenario: str = ""
    # file (relative to the log folder) of the moving target's template picture; "" = none
    target_image: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_yaml_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"format": LOG_FORMAT, "version": LOG_VERSION}
        if self.camera is not None:
            c = self.camera
            d["camera"] = {
                "width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                "distortion": [float(v) for v in c.distortion], "rate_hz": c.rate_hz,
            }
        d["T_body_cam"] = [[float(v) for v in row] for row in np.asarray(self.T_body_cam, dtype=float)]
        d["rates_hz"] = {str(k): float(v) for k, v in self.rates_hz.items()}
        d["streams"] = [str(s) for s in self.streams]
        d["source"] = self.source
        d["scenario"] = self.scenario
        if self.target_image:
            d["target_image"] = self.target_image
        d.update(self.extra)
        return d

    @classmethod
    def from_yaml_dict(cls, d: Any, path: Path) -> LogMeta:
        if not isinstance(d, dict):
            raise LogFormatError(path, "the top level must be a mapping")
        if d.get("format") != LOG_FORMAT:
            raise LogFormatError(path, f"'format' must be '{LOG_FORMAT}', got {d.get('format')!r}")
        if d.get("version") != LOG_VERSION:
            raise LogFormatError(path, f"unsupported 'version' {d.get('version')!r} (this fgslam reads {LOG_VERSION})")
        camera = None
        if d.get("camera") is not None:
            c = d["camera"]
            try:
                camera = CameraIntrinsics(
                    width=int(c["width"]), height=int(c["height"]), fx=float(c["fx"]), fy=float(c["fy"]),
                    cx=float(c["cx"]), cy=float(c["cy"]),
                    distortion=tuple(float(v) for v in c.get("distortion", [0.0] * 5)),  # type: ignore[arg-type]
                    rate_hz=float(c.get("rate_hz", 30.0)),
                )
            except KeyError as exc:
                raise LogFormatError(path, f"camera: missing key {exc.args[0]!r}") from exc
            except (TypeError, ValueError) as exc:
                raise LogFormatError(path, f"camera: {exc}") from exc
        try:
            T = np.asarray(d.get("T_body_cam", np.eye(4).tolist()), dtype=float)
        except (TypeError, ValueError) as exc:
            raise LogFormatError(path, f"T_body_cam: not a numeric matrix ({exc})") from exc
        if T.size != 16 or not np.all(np.isfinite(T)):
            raise LogFormatError(path, "T_body_cam must be a 4x4 row-major list of finite numbers")
        T = T.reshape(4, 4)
        if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise LogFormatError(path, "T_body_cam is not a rigid transform")
        streams_raw = d.get("streams")
        if streams_raw is None:
            streams: tuple[Sensor, ...] = DEFAULT_STREAMS
        else:
            try:
                streams = tuple(Sensor(s) for s in streams_raw)
            except ValueError as exc:
                known = ", ".join(s.value for s in Sensor)
                raise LogFormatError(path, f"streams: {exc} (known: {known})") from exc
        if Sensor.CAMERA in streams and camera is None:
            raise LogFormatError(path, "the log has a cam0 stream but meta.yaml has no 'camera' section")
        rates = d.get("rates_hz") or {}
        if not isinstance(rates, dict):
            raise LogFormatError(path, "rates_hz must be a mapping of stream name to Hz")
        target_image = d.get("target_image") or ""
        if not isinstance(target_image, str) or Path(target_image).is_absolute() or ".." in Path(target_image).parts:
            raise LogFormatError(path, f"target_image must name a file inside the log folder, got {target_image!r}")
        known_keys = {"format", "version", "camera", "T_body_cam", "rates_hz", "streams", "source", "scenario",
                      "target_image"}
        extra = {k: v for k, v in d.items() if k not in known_keys}
        return cls(camera=camera, T_body_cam=T, rates_hz={str(k): float(v) for k, v in rates.items()},
                   streams=streams, source=str(d.get("source", "")), scenario=str(d.get("scenario", "")),
                   target_image=target_image, extra=extra)


def _fmt(v: float) -> str:
    """Shortest text that reads back to the same float."""
    return repr(float(v))


def png_params(level: int) -> list[int]:
    """``cv2.imwrite`` parameters of a PNG at deflate ``level``: above 0 with the ``Up`` row filter only, not
    libpng's adaptive choice among all five (a 640x360 frame: 38 % less time for 3-4 % more bytes; decision log)."""
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level)]
    if level > 0 and hasattr(cv2, "IMWRITE_PNG_FILTER"):
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    return params


class LogWriter:
    """Write a log folder, one measurement at a time (streams may interleave in any order of sensors).

    ``with LogWriter(path, meta) as w: w.write(m)``. Timestamps within one stream must increase strictly.
    Images are written as PNG named ``<t_ns>.png`` (``png_compression`` 0-9). ``meta.yaml`` is written on
    close, listing the streams written (plus the ones ``meta.streams`` declares).
    """

    def __init__(self, path: str | Path, meta: LogMeta, png_compression: int = 1, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.meta = meta
        self.png_compression = int(png_compression)
        if self.path.exists() and any(self.path.iterdir()) and not overwrite:
            if (self.path / "meta.yaml").exists():
                raise LogFormatError(self.path, "a log already exists here (use overwrite)")
            raise LogFormatError(self.path, "the output folder is not empty")
        self.path.mkdir(parents=True, exist_ok=True)
        self._files: dict[Sensor, Any] = {}
        self._writers: dict[Sensor, Any] = {}
        self._last_t: dict[Sensor, int] = {}
        self._target_file: Any = None
        self.counts: dict[Sensor, int] = {}

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _writer(self, sensor: Sensor) -> Any:
        if sensor not in self._writers:
            p = self.path / STREAM_FILES[sensor]
            p.parent.mkdir(parents=True, exist_ok=True)
            if sensor is Sensor.CAMERA:
                (self.path / "cam0" / "data").mkdir(parents=True, exist_ok=True)
            f = p.open("w", newline="")
            w = csv.writer(f, lineterminator="\n")
            w.writerow(("t_ns", *STREAM_COLUMNS[sensor]))
            self._files[sensor] = f
            self._writers[sensor] = w
            self.counts[sensor] = 0
        return self._writers[sensor]

    def image_path(self, t_ns: int) -> Path:
        """Where the image of time ``t_ns`` is stored."""
        return self.path / "cam0" / "data" / f"{t_ns}.png"

    def write(self, m: Measurement) -> None:
        """Append one measurement to its stream."""
        t_ns = int(m.t_ns)
        last = self._last_t.get(m.sensor)
        if last is not None and t_ns <= last:
            raise LogFormatError(self.path / STREAM_FILES[m.sensor],
                                 f"timestamps must increase: {t_ns} after {last}")
        w = self._writer(m.sensor)
        if m.sensor is Sensor.CAMERA:
            frame: CameraFrame = m.data  # type: ignore[assignment]
            name = f"{t_ns}.png"
            if frame.image is not None:
                self.write_image_file(t_ns, frame.image)
            elif frame.path is not None:  # an image already stored as PNG elsewhere: copied, not decoded again
                self.copy_image_file(t_ns, frame.path)
            w.writerow((t_ns, name))
        else:
            w.writerow((t_ns, *(_fmt(v) for v in m.data[: len(STREAM_COLUMNS[m.sensor])])))
        self._last_t[m.sensor] = t_ns
        self.counts[m.sensor] += 1

    def write_image_file(self, t_ns: int, image: np.ndarray) -> None:
        """Encode and store an image (without adding its row; :meth:`write` does both)."""
        self.image_path(t_ns).parent.mkdir(parents=True, exist_ok=True)
        ok = cv2.imwrite(str(self.image_path(t_ns)), image, png_params(self.png_compression))
        if not ok:
            raise LogFormatError(self.image_path(t_ns), "could not write image")

    def copy_image_file(self, t_ns: int, source: str | Path) -> None:
        """Store the PNG file ``source`` as the image of time ``t_ns`` (a byte copy: the same pixels, no encoding)."""
        dest = self.image_path(t_ns)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            shutil.copyfile(source, dest)
        except OSError as exc:
            raise LogFormatError(dest, f"could not write image (a copy of {source}): {exc.strerror or exc}") from exc

    def write_camera_row(self, t_ns: int) -> None:
        """Add the ``cam0/data.csv`` row of an image already stored by :meth:`write_image_file`."""
        self.write(Measurement(t_ns, Sensor.CAMERA, CameraFrame(image=None)))  # type: ignore[arg-type]

    def write_target(self, t_ns: int, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Append a ground-truth pose of the moving target on the floor."""
        if self._target_file is None:
            self._target_file = (self.path / TARGET_FILE).open("w", newline="")
            self._target_file.write("t_ns," + ",".join(TARGET_COLUMNS) + "\n")
        self._target_file.write(f"{int(t_ns)},{_fmt(x_m)},{_fmt(y_m)},{_fmt(yaw_rad)}\n")

    def write_target_image(self, image: np.ndarray, name: str = TARGET_IMAGE_FILE) -> None:
        """Store the moving target's template picture (PNG) and name it in ``meta.yaml`` (``target_image``)."""
        path = self.path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), image, png_params(self.png_compression)):
            raise LogFormatError(path, "could not write the target image")
        self.meta.target_image = name

    def close(self) -> None:
        """Flush every stream and write ``meta.yaml``."""
        for f in self._files.values():
            f.close()
        if self._target_file is not None:
            self._target_file.close()
            self._target_file = None
        self._files.clear()
        written = set(self.counts)
        streams = tuple(s for s in Sensor if s in written or s in self.meta.streams)
        self.meta.streams = streams
        with (self.path / "meta.yaml").open("w") as f:
            yaml.safe_dump(self.meta.to_yaml_dict(), f, sort_keys=False, default_flow_style=None)


def _read_rows(path: Path, columns: tuple[str, ...], strict: bool,
               problems: list[LogFormatError]) -> tuple[np.ndarray, list[list[str]]]:
    """Read a CSV whose header is ``t_ns,*columns``; returns (t_ns array, raw rows) with bad rows handled."""
    if not path.is_file():
        raise LogFormatError(path, "missing file")
    t_list: list[int] = []
    rows: list[list[str]] = []
    expected = ["t_ns", *columns]

    def bad(line: int, msg: str) -> None:
        err = LogFormatError(path, msg, line)
        if strict:
            raise err
        problems.append(err)

    with path.open(newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise LogFormatError(path, "empty file (expected the header " + ",".join(expected) + ")") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise LogFormatError(path, f"unreadable header ({exc})", 1) from exc
        header = [h.strip().lstrip("#").strip() for h in header]
        if header != expected:
            raise LogFormatError(path, f"header must be {','.join(expected)}, got {','.join(header)}", 1)
        last_t: int | None = None
        line = 1
        while True:
            try:
                row = next(reader)
            except StopIteration:
                break
            except (csv.Error, UnicodeDecodeError) as exc:
                line += 1
                bad(line, f"unreadable row ({exc})")
                continue
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(expected):
                bad(line, f"expected {len(expected)} columns, got {len(row)}")
                continue
            try:
                t = int(row[0])
            except ValueError:
                bad(line, f"t_ns must be an integer, got {row[0]!r}")
                continue
            if last_t is not None and t <= last_t:
                kind = "duplicate" if t == last_t else "out-of-order"
                bad(line, f"{kind} timestamp {t} (previous {last_t})")
                continue
            t_list.append(t)
            rows.append(row[1:])
            last_t = t
    return np.asarray(t_list, dtype=np.int64), rows


def _parse_floats(path: Path, t_ns: np.ndarray, rows: list[list[str]], strict: bool,
                  problems: list[LogFormatError]) -> tuple[np.ndarray, np.ndarray]:
    """Convert raw rows to a float array; non-numeric or non-finite values are errors (or skipped)."""
    if not rows:
        return t_ns[:0], np.zeros((0, 0))
    try:
        values = np.asarray(rows, dtype=float)
        if np.all(np.isfinite(values)):
            return t_ns, values
    except ValueError:
        pass
    keep_t: list[int] = []
    keep_v: list[list[float]] = []
    for t, row in zip(t_ns, rows, strict=True):
        try:
            v = [float(c) for c in row]
        except ValueError:
            err = LogFormatError(path, f"non-numeric value in row {row}", _row_line(path, int(t)))
            if strict:
                raise err from None
            problems.append(err)
            continue
        if not all(math.isfinite(x) for x in v):
            err = LogFormatError(path, "non-finite value (NaN or inf)", _row_line(path, int(t)))
            if strict:
                raise err
            problems.append(err)
            continue
        keep_t.append(int(t))
        keep_v.append(v)
    return np.asarray(keep_t, dtype=np.int64), np.asarray(keep_v, dtype=float).reshape(len(keep_v), -1)


def _row_line(path: Path, t_ns: int) -> int | None:
    """Line number of the row with timestamp ``t_ns`` (for error messages; reads the file again)."""
    prefix = f"{t_ns},"
    with path.open() as f:
        for n, text in enumerate(f, start=1):
            if text.startswith(prefix):
                return n
    return None


_RECORD = {
    Sensor.NAVDATA: lambda v: Navdata(*v),
    Sensor.ALTITUDE: lambda v: SonarAltitude(*v),
    Sensor.ATTITUDE: lambda v: Attitude(*v),
    Sensor.IMU: lambda v: Imu(*v),
    Sensor.GROUND_TRUTH: lambda v: GroundTruthPose(*v),
}


class LogReader(FileReplay):
    """Read a log folder; replay it as a :class:`~fgslam.drivers.base.Driver`.

    ``strict=True`` (default) raises :class:`LogFormatError` on the first bad row, file or image;
    ``strict=False`` skips bad rows and unreadable images, recording each in :attr:`problems`.
    Images are loaded lazily while streaming.
    """

    name = "log"

    def __init__(self, path: str | Path, strict: bool = True, load_images: bool = True) -> None:
        self.path = Path(path)
        self.strict = strict
        self.load_images = load_images
        self.problems: list[LogFormatError] = []
        if not self.path.is_dir():
            raise LogFormatError(self.path, "not a log folder (no such directory)")
        meta_path = self.path / "meta.yaml"
        if not meta_path.is_file():
            raise LogFormatError(meta_path, "missing file (is this an fgslam log?)")
        try:
            raw = yaml.safe_load(meta_path.read_text())
        except yaml.YAMLError as exc:
            raise LogFormatError(meta_path, f"not valid YAML ({str(exc).splitlines()[0]})") from exc
        self.meta = LogMeta.from_yaml_dict(raw, meta_path)
        self._arrays: dict[Sensor, tuple[np.ndarray, Any]] = {}
        for sensor in self.meta.streams:
            self._arrays[sensor] = self._load_stream(sensor)

    # -- Driver protocol (open/close/stream: FileReplay) ---------------------------------------------
    def ground_truth(self) -> Trajectory | None:
        """The ground-truth trajectory ``T_world_body`` or ``None`` if the log has none."""
        if Sensor.GROUND_TRUTH not in self._arrays:
            return None
        t, v = self._arrays[Sensor.GROUND_TRUTH]
        return Trajectory(t, v[:, :3], v[:, 3:7], name="groundtruth")

    def reference(self) -> Trajectory | None:
        """The recording's own estimate kept beside the log (``reference.tum``: an on-board driver's odometry, an
        autopilot's estimate), or ``None``."""
        from fgslam.io.tum import read_trajectory  # here: the log writer process does not need scipy

        path = self.path / REFERENCE_FILE
        if not path.is_file():
            return None
        ref = read_trajectory(path)
        return ref if len(ref) else None

    # -- access ------------------------------------------------------------------------------------------
    @property
    def streams(self) -> tuple[Sensor, ...]:
        return tuple(self._arrays)

    def times(self, sensor: Sensor) -> np.ndarray:
        """Timestamps (int64 ns) of one stream (empty if the log lacks it)."""
        if sensor not in self._arrays:
            return np.zeros(0, dtype=np.int64)
        return self._arrays[sensor][0]

    def values(self, sensor: Sensor) -> np.ndarray:
        """The (N, columns) float array of a numeric stream."""
        if sensor is Sensor.CAMERA:
            raise ValueError("the camera stream has file names, not values: use image_files()")
        if sensor not in self._arrays:
            return np.zeros((0, len(STREAM_COLUMNS[sensor])))
        return self._arrays[sensor][1]

    def image_files(self) -> list[Path]:
        """Paths of the images, in time order."""
        if Sensor.CAMERA not in self._arrays:
            return []
        return [self.path / "cam0" / "data" / n for n in self._arrays[Sensor.CAMERA][1]]

    def read_image(self, path: Path) -> np.ndarray:
        """Load one image, raising :class:`LogFormatError` if it is missing or cannot be decoded."""
        if not path.is_file():
            raise LogFormatError(path, "missing image")
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise LogFormatError(path, "corrupt or unreadable image")
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise LogFormatError(path, f"image must be 8-bit gray or BGR, got {img.dtype} {img.shape}")
        return img

    def target_poses(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Ground truth of the moving target (``t_ns``, (N, 3) x, y, yaw) if the log has ``target.csv``."""
        p = self.path / TARGET_FILE
        if not p.is_file():
            return None
        t, rows = _read_rows(p, TARGET_COLUMNS, self.strict, self.problems)
        return _parse_floats(p, t, rows, self.strict, self.problems)

    def target_image(self) -> np.ndarray | None:
        """The moving target's template picture that ``meta.yaml`` names (``target_image``), or None.

        A missing or undecodable file raises :class:`LogFormatError` naming it (lenient: recorded in
        :attr:`problems`, None). A moving-target log without the key (written before it existed) gets a warning.
        """
        name = self.meta.target_image
        if not name:
            if self.meta.scenario == "moving-target" or (self.path / TARGET_FILE).is_file():
                log.warning("%s: a moving-target log without 'target_image' in meta.yaml (written before fgslam "
                            "stored the target picture): the front-end runs without the target; simulate it again",
                            self.path)
            return None
        path = self.path / name
        try:
            if not path.is_file():
                raise LogFormatError(path, "missing target image (named by meta.yaml's target_image)")
            try:
                return self.read_image(path)
            except LogFormatError as exc:
                raise LogFormatError(path, f"target image: {exc.reason}") from exc
        except LogFormatError as exc:
            if self.strict:
                raise
            self.problems.append(exc)
            log.warning("%s; the front-end runs without the target", exc)
            return None

    def summary(self) -> dict[str, Any]:
        """What the log holds: per stream count, time span and mean rate; ground-truth path length."""
        out: dict[str, Any] = {"path": str(self.path), "source": self.meta.source, "scenario": self.meta.scenario}
        streams: dict[str, Any] = {}
        for s in self.streams:
            t = self.times(s)
            n = len(t)
            span = float((t[-1] - t[0]) / 1e9) if n > 1 else 0.0
            streams[s.value] = {
                "count": n,
                "t_start_s": float(t[0] / 1e9) if n else None,
                "duration_s": span,
                "rate_hz": (n - 1) / span if span > 0 else None,
                "declared_rate_hz": self.meta.rates_hz.get(s.value),
            }
        out["streams"] = streams
        if self.meta.camera is not None:
            c = self.meta.camera
            out["camera"] = {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                             "distortion": list(c.distortion), "rate_hz": c.rate_hz}
        gt = self.ground_truth()
        if gt is not None:
            out["groundtruth_path_length_m"] = gt.path_length_m()
        out["problems"] = [str(p) for p in self.problems]
        return out

    # -- internals ---------------------------------------------------------------------------------------
    def _load_stream(self, sensor: Sensor) -> tuple[np.ndarray, Any]:
        path = self.path / STREAM_FILES[sensor]
        t, rows = _read_rows(path, STREAM_COLUMNS[sensor], self.strict, self.problems)
        if sensor is Sensor.CAMERA:
            names = [r[0].strip() for r in rows]
            return t, names
        t, values = _parse_floats(path, t, rows, self.strict, self.problems)
        if values.size == 0:
            values = np.zeros((0, len(STREAM_COLUMNS[sensor])))
        if sensor is Sensor.GROUND_TRUTH and len(values):
            norms = np.linalg.norm(values[:, 3:7], axis=1)
            bad = np.abs(norms - 1.0) > 1e-3
            if np.any(bad):
                i = int(np.argmax(bad))
                err = LogFormatError(path, f"quaternion is not unit (norm {norms[i]:.6f})", _row_line(path, int(t[i])))
                if self.strict:
                    raise err
                self.problems.append(err)
                t, values = t[~bad], values[~bad]
        return t, values

    def _iter_stream(self, sensor: Sensor) -> Iterator[Measurement]:
        t, data = self._arrays[sensor]
        if sensor is Sensor.CAMERA:
            paths = [self.path / "cam0" / "data" / name for name in data]
            if not self.load_images:
                for t_ns, path in zip(t.tolist(), paths, strict=True):
                    yield Measurement(t_ns, sensor, CameraFrame(image=None, path=str(path)))  # type: ignore[arg-type]
                return
            # the next IMAGE_PREFETCH images are decoded in a thread while this one is used (cv2.imread releases
            # the GIL: the decoding runs on the other core); errors surface in stream order, as without it
            pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fgslam-imread")
            ahead: collections.deque[concurrent.futures.Future[np.ndarray]] = collections.deque()
            try:
                for k, (t_ns, path) in enumerate(zip(t.tolist(), paths, strict=True)):
                    while len(ahead) < IMAGE_PREFETCH and k + len(ahead) < len(paths):
                        ahead.append(pool.submit(self.read_image, paths[k + len(ahead)]))
                    try:
                        img = ahead.popleft().result()
                    except LogFormatError as exc:
                        if self.strict:
                            raise
                        self.problems.append(exc)
                        continue
                    yield Measurement(t_ns, sensor, CameraFrame(image=img, path=str(path)))  # type: ignore[arg-type]
            finally:
                for f in ahead:
                    f.cancel()
                pool.shutdown(wait=True)
            return
        make = _RECORD[sensor]
        for t_ns, row in zip(t.tolist(), data.tolist(), strict=True):
            yield Measurement(t_ns, sensor, make(row))


def read_trajectory_or_log(path: str | Path, fmt: str | None = None, *, strict: bool = True,
                           problems: list[TrajectoryError] | None = None) -> Trajectory:
    """A trajectory file (:func:`fgslam.io.tum.read_trajectory`) or, for a log folder, the log's ground truth."""
    from fgslam.io.tum import read_trajectory

    p = Path(path)
    if not p.is_dir():
        return read_trajectory(p, fmt, strict=strict, problems=problems)
    gt = LogReader(p, strict=strict).ground_truth()
    if gt is None:
        raise TrajectoryError(p, "the log has no ground truth (groundtruth.csv)")
    return gt
