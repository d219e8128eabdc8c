"""The fgslam map: a run's optimized keyframes, landmarks, observations and descriptors, as plain files (no pickle).

``RUN/map/`` (format ``fgslam-map`` version 2; the full description is docs/map-format.md)::

    meta.yaml         format: fgslam-map, version: 2, camera (undistorted pinhole: width, height, fx, fy, cx, cy),
                      T_body_cam (4x4 row-major), source (the log), frames (world z up, body FLU, camera OpenCV),
                      descriptor: {type: orb|sift, dtype: uint8|float32, length: 32|128} (absent: no descriptors),
                      flight_sources: {flight: log} (optional: a merged map's logs)
    keyframes.csv     index,t_ns,px_m,py_m,pz_m,qw,qx,qy,qz          T_world_body of each keyframe
    landmarks.csv     id,x_m,y_m,z_m,n_obs                           world positions, observation counts
    observations.csv  landmark_id,keyframe_index,u_px,v_px           undistorted pixels
    descriptors.csv   id,descriptor_hex                              one row per landmark (same ids as
                      landmarks.csv): the descriptor's raw bytes (``dtype``, little-endian) as hexadecimal digits;
                      ORB: 32 bytes = 64 digits, SIFT: 128 float32 = 1024 digits
    flights.csv       keyframe_index,flight                          optional (a merged map, ``fgslam merge``):
                      the flight (log folder name) of every keyframe; absent: one flight, named after ``source``

Version 1 maps (no ``descriptors.csv``, no ``descriptor`` key) are still read: ``MapData.descriptors`` is then
``None`` and relocalising in such a map raises a clear error. Written by ``fgslam replay --method isam2`` and
``fgslam run`` from the batch bundle adjustment; read with :func:`read_map`. A missing or malformed file raises
:class:`~fgslam.errors.LogFormatError` naming the file and, for a bad row, its line.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fgslam.errors import LogFormatError

MAP_FORMAT = "fgslam-map"
MAP_VERSION = 2
READABLE_VERSIONS = (1, 2)
# descriptor type -> (numpy dtype, length)
DESCRIPTOR_TYPES: dict[str, tuple[str, int]] = {"orb": ("uint8", 32), "sift": ("float32", 128)}

_KEYFRAMES_HEADER = ("index", "t_ns", "px_m", "py_m", "pz_m", "qw", "qx", "qy", "qz")
_LANDMARKS_HEADER = ("id", "x_m", "y_m", "z_m", "n_obs")
_OBSERVATIONS_HEADER = ("landmark_id", "keyframe_index", "u_px", "v_px")
_DESCRIPTORS_HEADER = ("id", "descriptor_hex")
_FLIGHTS_HEADER = ("keyframe_index", "flight")


@dataclass
class MapData:
    """Keyframes (index, t_ns, 7-vector pose), landmarks (id -> xyz, n_obs), observations (N, 4) and, from
    version 2, one descriptor per landmark (``descriptors`` (L, D), row i for ``landmark_ids[i]``; ``features``
    names the type, ``orb`` or ``sift``)."""

    keyframe_index: np.ndarray
    keyframe_t_ns: np.ndarray
    keyframe_poses: np.ndarray  # (K, 7) px, py, pz, qw, qx, qy, qz
    landmark_ids: np.ndarray
    landmark_xyz_m: np.ndarray
    landmark_n_obs: np.ndarray
    observations: np.ndarray  # (N, 4) landmark_id, keyframe_index, u_px, v_px
    camera: dict[str, Any] = field(default_factory=dict)
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    source: str = ""
    descriptors: np.ndarray | None = None  # (L, 32) uint8 (ORB) or (L, 128) float32 (SIFT)
    features: str = ""  # "orb" or "sift" when descriptors are present
    version: int = MAP_VERSION
    keyframe_flight: list[str] | None = None  # flights.csv: the flight (log folder name) of each keyframe
    flight_sources: dict[str, str] | None = None  # meta.yaml flight_sources: each flight's log (a merged map)

    def source_of(self, flight: str) -> str:
        """The log a flight of the map was made from (``flight_sources``, else ``source``)."""
        return (self.flight_sources or {}).get(flight, self.source)

    def flights(self) -> list[str]:
        """The flights of the map in order of first appearance (one, named after ``source``, when unlabelled)."""
        if self.keyframe_flight is None:
            return [flight_name(self.source)]
        return list(dict.fromkeys(self.keyframe_flight))

    def flight_of_keyframes(self) -> list[str]:
        """The flight of each keyframe (``keyframe_flight``, or the ``source``'s name for every keyframe)."""
        if self.keyframe_flight is None:
            return [flight_name(self.source)] * len(self.keyframe_index)
        return list(self.keyframe_flight)


def flight_name(source: str) -> str:
    """A flight's name: the name of its log folder (``runs/f1`` -> ``f1``; a run's recording ``runs/r2/log`` ->
    ``r2``, the run's name); ``flight`` when unknown."""
    p = Path(str(source).rstrip("/")) if source else Path()
    name = p.name
    if name == "log" and p.parent.name:  # fgslam run records its log in RUN/log
        name = p.parent.name
    return name or "flight"


def _descriptor_spec(m: MapData) -> tuple[str, np.dtype, int]:
    if m.features not in DESCRIPTOR_TYPES:
        raise ValueError(f"MapData.features must be one of {sorted(DESCRIPTOR_TYPES)} with descriptors, "
                         f"got {m.features!r}")
    dtype, length = DESCRIPTOR_TYPES[m.features]
    d = np.asarray(m.descriptors)
    if d.shape != (len(m.landmark_ids), length):
        raise ValueError(f"MapData.descriptors must be ({len(m.landmark_ids)}, {length}) for {m.features}, "
                         f"got {d.shape}")
    return m.features, np.dtype(dtype).newbyteorder("<"), length


def write_map(path: str | Path, m: MapData) -> Path:
    """Write ``m`` into the folder ``path`` (created). Without descriptors the map is still version 2, with
    no ``descriptors.csv`` (it cannot be relocalised in)."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    meta: dict[str, Any] = {
        "format": MAP_FORMAT, "version": MAP_VERSION, "camera": m.camera,
        "T_body_cam": [[float(v) for v in row] for row in np.asarray(m.T_body_cam)], "source": m.source,
        "frames": "world z up, body x forward y left z up (FLU), camera OpenCV (x right, y down, z forward)"}
    if m.flight_sources:
        meta["flight_sources"] = {str(k): str(v) for k, v in m.flight_sources.items()}
    spec = _descriptor_spec(m) if m.descriptors is not None else None
    if spec is not None:
        meta["descriptor"] = {"type": spec[0], "dtype": spec[1].name, "length": spec[2]}
    (p / "meta.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    with (p / "keyframes.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(_KEYFRAMES_HEADER)
        for i, t, pose in zip(m.keyframe_index.tolist(), m.keyframe_t_ns.tolist(), m.keyframe_poses.tolist(),
                              strict=True):
            w.writerow((i, t, *(repr(float(v)) for v in pose)))
    with (p / "landmarks.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(_LANDMARKS_HEADER)
        for j, xyz, n in zip(m.landmark_ids.tolist(), m.landmark_xyz_m.tolist(), m.landmark_n_obs.tolist(),
                             strict=True):
            w.writerow((j, *(repr(float(v)) for v in xyz), n))
    with (p / "observations.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(_OBSERVATIONS_HEADER)
        for j, k, u, v in m.observations.tolist():
            w.writerow((int(j), int(k), repr(float(u)), repr(float(v))))
    desc_path = p / "descriptors.csv"
    if spec is not None:
        d = np.ascontiguousarray(np.asarray(m.descriptors).astype(spec[1]))
        with desc_path.open("w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(_DESCRIPTORS_HEADER)
            for j, row in zip(m.landmark_ids.tolist(), d, strict=True):
                w.writerow((int(j), row.tobytes().hex()))
    elif desc_path.exists():
        desc_path.unlink()  # a stale file of an earlier map in the same folder
    flights_path = p / "flights.csv"
    if m.keyframe_flight is not None:
        if len(m.keyframe_flight) != len(m.keyframe_index):
            raise ValueError(f"MapData.keyframe_flight must have one name per keyframe ({len(m.keyframe_index)}), "
                             f"got {len(m.keyframe_flight)}")
        with flights_path.open("w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(_FLIGHTS_HEADER)
            for k, name in zip(m.keyframe_index.tolist(), m.keyframe_flight, strict=True):
                w.writerow((int(k), str(name)))
    elif flights_path.exists():
        flights_path.unlink()
    return p


def _read_flights(path: Path, keyframe_index: np.ndarray) -> list[str]:
    """``flights.csv``: one flight name per keyframe of keyframes.csv, in its order."""
    by_kf: dict[int, str] = {}
    known = set(keyframe_index.tolist())
    for n, (k_cell, name) in _rows(path, _FLIGHTS_HEADER):
        try:
            k = int(k_cell)
        except ValueError:
            raise LogFormatError(path, f"keyframe_index must be an integer, got {k_cell!r}", n) from None
        if k not in known:
            raise LogFormatError(path, f"keyframe_index {k} is not in keyframes.csv", n)
        if k in by_kf:
            raise LogFormatError(path, f"duplicate keyframe_index {k}", n)
        if not name.strip():
            raise LogFormatError(path, "flight must not be empty", n)
        by_kf[k] = name.strip()
    missing = [k for k in keyframe_index.tolist() if k not in by_kf]
    if missing:
        raise LogFormatError(path, f"no flight for {len(missing)} keyframe(s), e.g. index {missing[0]}")
    return [by_kf[k] for k in keyframe_index.tolist()]


def _rows(path: Path, header: tuple[str, ...]) -> list[tuple[int, list[str]]]:
    """``(line number, cells)`` of every data row, header checked; blank lines skipped."""
    if not path.is_file():
        raise LogFormatError(path, "missing file")
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(c.strip() for c in rows[0]) != header:
        raise LogFormatError(path, f"header must be {','.join(header)}", 1)
    out = []
    for n, r in enumerate(rows[1:], start=2):
        if not r or all(not c.strip() for c in r):
            continue
        if len(r) != len(header):
            raise LogFormatError(path, f"expected {len(header)} columns ({','.join(header)}), got {len(r)}", n)
        out.append((n, r))
    return out


def _read_csv(path: Path, header: tuple[str, ...], int_columns: tuple[int, ...] = ()) -> tuple[np.ndarray,
                                                                                                  list[int]]:
    """The numeric rows of ``path`` as floats (N, len(header)) and their line numbers."""
    rows = _rows(path, header)
    out = np.zeros((len(rows), len(header)))
    for i, (n, r) in enumerate(rows):
        for c, cell in enumerate(r):
            try:
                v = int(cell) if c in int_columns else float(cell)
            except ValueError:
                kind = "an integer" if c in int_columns else "a number"
                raise LogFormatError(path, f"{header[c]} must be {kind}, got {cell!r}", n) from None
            if not np.isfinite(v):
                raise LogFormatError(path, f"{header[c]} must be finite, got {cell!r}", n)
            out[i, c] = v
    return out, [n for n, _ in rows]


def _unique_ids(path: Path, ids: np.ndarray, lines: list[int], what: str) -> None:
    seen: set[int] = set()
    for j, n in zip(ids.tolist(), lines, strict=True):
        if j in seen:
            raise LogFormatError(path, f"duplicate {what} {j}", n)
        seen.add(j)


def _read_descriptors(path: Path, meta_path: Path, spec: Any, landmark_ids: np.ndarray) -> tuple[np.ndarray, str]:
    if not isinstance(spec, dict) or spec.get("type") not in DESCRIPTOR_TYPES:
        raise LogFormatError(meta_path, f"descriptor.type must be one of {', '.join(sorted(DESCRIPTOR_TYPES))}, "
                                        f"got {spec!r}")
    kind = str(spec["type"])
    dtype_name, length = DESCRIPTOR_TYPES[kind]
    if spec.get("dtype") != dtype_name or spec.get("length") != length:
        raise LogFormatError(meta_path, f"descriptor of type {kind} must have dtype {dtype_name} and length "
                                        f"{length}, got dtype {spec.get('dtype')!r}, length {spec.get('length')!r}")
    dtype = np.dtype(dtype_name).newbyteorder("<")
    n_hex = 2 * dtype.itemsize * length
    by_id: dict[int, np.ndarray] = {}
    for n, (id_cell, hex_cell) in _rows(path, _DESCRIPTORS_HEADER):
        try:
            j = int(id_cell)
        except ValueError:
            raise LogFormatError(path, f"id must be an integer, got {id_cell!r}", n) from None
        h = hex_cell.strip()
        if len(h) != n_hex:
            raise LogFormatError(path, f"descriptor_hex must have {n_hex} hexadecimal digits for {kind}, "
                                       f"got {len(h)}", n)
        try:
            d = np.frombuffer(bytes.fromhex(h), dtype=dtype)
        except ValueError:
            raise LogFormatError(path, "descriptor_hex is not hexadecimal", n) from None
        if not np.all(np.isfinite(d)):
            raise LogFormatError(path, "descriptor has non-finite values", n)
        if j in by_id:
            raise LogFormatError(path, f"duplicate id {j}", n)
        by_id[j] = d
    missing = [j for j in landmark_ids.tolist() if j not in by_id]
    if missing:
        raise LogFormatError(path, f"no descriptor for {len(missing)} landmark(s) of landmarks.csv, "
                                   f"e.g. id {missing[0]}")
    extra = sorted(set(by_id) - set(landmark_ids.tolist()))
    if extra:
        raise LogFormatError(path, f"descriptor of an unknown landmark id {extra[0]} (not in landmarks.csv)")
    out = np.stack([by_id[j] for j in landmark_ids.tolist()]) if len(landmark_ids) else np.zeros((0, length))
    return out.astype(np.dtype(dtype_name)), kind


def read_map(path: str | Path) -> MapData:
    """Read a map folder written by :func:`write_map` (version 1 or 2); a missing or malformed file raises
    LogFormatError naming the file (and the line of a bad row)."""
    p = Path(path)
    if not p.is_dir():
        raise LogFormatError(p, "no such map folder")
    meta_path = p / "meta.yaml"
    if not meta_path.is_file():
        raise LogFormatError(meta_path, "missing file (is this an fgslam map?)")
    try:
        meta = yaml.safe_load(meta_path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise LogFormatError(meta_path, f"not valid YAML ({' '.join(str(exc).split())[:120]})") from exc
    if not isinstance(meta, dict) or meta.get("format") != MAP_FORMAT:
        raise LogFormatError(meta_path, f"not an {MAP_FORMAT} (format: {MAP_FORMAT} missing)")
    version = meta.get("version")
    if version not in READABLE_VERSIONS:
        raise LogFormatError(meta_path, f"{MAP_FORMAT} version {version!r} is not supported (this fgslam reads "
                                        f"versions {', '.join(map(str, READABLE_VERSIONS))})")
    try:
        T_body_cam = np.asarray(meta.get("T_body_cam", np.eye(4).tolist()), dtype=float)
    except (TypeError, ValueError):
        T_body_cam = np.zeros(0)
    if T_body_cam.shape != (4, 4) or not np.all(np.isfinite(T_body_cam)):
        raise LogFormatError(meta_path, "T_body_cam must be a 4x4 matrix of numbers")
    kf_path, lm_path, obs_path = p / "keyframes.csv", p / "landmarks.csv", p / "observations.csv"
    kf, kf_lines = _read_csv(kf_path, _KEYFRAMES_HEADER, int_columns=(0, 1))
    lm, lm_lines = _read_csv(lm_path, _LANDMARKS_HEADER, int_columns=(0, 4))
    obs, _ = _read_csv(obs_path, _OBSERVATIONS_HEADER, int_columns=(0, 1))
    _unique_ids(kf_path, kf[:, 0].astype(np.int64), kf_lines, "keyframe index")
    landmark_ids = lm[:, 0].astype(np.int64)
    _unique_ids(lm_path, landmark_ids, lm_lines, "landmark id")
    t_ns = np.asarray([int(r[1]) for _, r in _rows(kf_path, _KEYFRAMES_HEADER)], dtype=np.int64)  # ns exactly
    descriptors, features = None, ""
    if version >= 2 and meta.get("descriptor") is not None:
        descriptors, features = _read_descriptors(p / "descriptors.csv", meta_path, meta["descriptor"], landmark_ids)
    kf_index = kf[:, 0].astype(np.int64)
    flights = _read_flights(p / "flights.csv", kf_index) if (p / "flights.csv").is_file() else None
    sources = meta.get("flight_sources")
    if sources is not None and not (isinstance(sources, dict) and all(isinstance(v, str) for v in sources.values())):
        raise LogFormatError(meta_path, "flight_sources must map each flight to its log's path")
    return MapData(kf_index, t_ns, kf[:, 2:9], landmark_ids, lm[:, 1:4],
                   lm[:, 4].astype(np.int64), obs, meta.get("camera") or {}, T_body_cam, str(meta.get("source", "")),
                   descriptors, features, int(version), flights,
                   {str(k): v for k, v in sources.items()} if sources else None)
