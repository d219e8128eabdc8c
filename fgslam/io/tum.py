"""Trajectory files: TUM (``t x y z qx qy qz qw``), KITTI poses (3x4 row-major) and EuRoC ground-truth CSV.

Every reader returns a :class:`~fgslam.types.Trajectory` (``T_world_body``, int ns stamps) and raises
:class:`~fgslam.errors.TrajectoryError` naming the file and line of the first bad row. With ``strict=False``
bad rows are skipped and appended to ``problems`` (a list the caller passes) so that nothing good is lost.
Timestamps are parsed as decimals, so a TUM stamp such as ``1311868164.363181`` becomes exact nanoseconds.
Writers take a path or an open text handle.
"""

from __future__ import annotations

from collections.abc import Iterator
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import IO

import numpy as np

from fgslam.errors import TrajectoryError
from fgslam.geometry import quat_wxyz_from_rot, rot_from_quat_wxyz
from fgslam.types import NS_PER_S, Trajectory

PathOrFile = str | Path | IO[str]
FORMATS = ("tum", "kitti", "euroc")
# Largest departure from a unit norm accepted in a file's quaternion (it is then normalised).
QUAT_NORM_TOLERANCE = 1e-2


def seconds_text_to_ns(text: str) -> int:
    """Exact integer nanoseconds of a decimal seconds string (``"1311868164.363181"``, ``"1.4e9"``)."""
    value = Decimal(text) * NS_PER_S
    if not value.is_finite():
        raise ValueError(f"not a finite time: {text!r}")
    return int(value.to_integral_value())


def ns_to_seconds_text(t_ns: int) -> str:
    """Seconds with 9 decimals, exact for any int nanoseconds (negative too)."""
    sign = "-" if t_ns < 0 else ""
    q, r = divmod(abs(int(t_ns)), NS_PER_S)
    return f"{sign}{q}.{r:09d}"


def _lines(source: PathOrFile) -> tuple[Path, Iterator[str], IO[str] | None]:
    """(name for messages, line iterator, handle to close or None)."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise TrajectoryError(path, "missing file")
        try:
            f = path.open()
        except OSError as exc:
            raise TrajectoryError(path, f"cannot read ({exc.strerror or exc})") from exc
        return path, iter(f), f
    return Path(getattr(source, "name", "<stream>")), iter(source), None


def _split(text: str) -> list[str]:
    return text.replace(",", " ").split()


class _Rows:
    """Collects rows; turns a bad row into an error (strict) or a recorded problem."""

    def __init__(self, path: Path, strict: bool, problems: list[TrajectoryError] | None) -> None:
        self.path = path
        self.strict = strict
        self.problems = problems if problems is not None else []
        self.t_ns: list[int] = []
        self.positions: list[np.ndarray] = []
        self.quats: list[np.ndarray] = []

    def bad(self, line: int, msg: str) -> None:
        err = TrajectoryError(self.path, msg, line)
        if self.strict:
            raise err
        self.problems.append(err)

    def add(self, line: int, t_ns: int, p: np.ndarray, q_wxyz: np.ndarray, check_order: bool = True) -> None:
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q_wxyz))):
            self.bad(line, "non-finite value (NaN or inf)")
            return
        norm = float(np.linalg.norm(q_wxyz))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            self.bad(line, f"quaternion is not unit (norm {norm:.6f})")
            return
        if check_order and self.t_ns and t_ns <= self.t_ns[-1]:
            kind = "duplicate" if t_ns == self.t_ns[-1] else "out-of-order"
            self.bad(line, f"{kind} timestamp {ns_to_seconds_text(t_ns)} s (previous "
                           f"{ns_to_seconds_text(self.t_ns[-1])} s)")
            return
        self.t_ns.append(t_ns)
        self.positions.append(p)
        self.quats.append(q_wxyz / norm)

    def trajectory(self, name: str) -> Trajectory:
        n = len(self.t_ns)
        return Trajectory(np.asarray(self.t_ns, dtype=np.int64), np.asarray(self.positions).reshape(n, 3),
                          np.asarray(self.quats).reshape(n, 4), name=name)


def read_tum(source: PathOrFile, *, strict: bool = True, problems: list[TrajectoryError] | None = None,
             name: str | None = None) -> Trajectory:
    """Read a TUM file: ``timestamp[s] tx ty tz qx qy qz qw`` per line (spaces or commas; ``#`` comments).

    Bad rows (wrong column count, non-numeric or non-finite values, non-unit quaternion, duplicate or
    out-of-order timestamp) raise :class:`TrajectoryError`, or are skipped into ``problems`` if not ``strict``.
    """
    path, lines, handle = _lines(source)
    rows = _Rows(path, strict, problems)
    try:
        for n, text in enumerate(lines, start=1):
            text = text.strip()
            if not text or text.startswith("#"):
                continue
            cols = _split(text)
            if len(cols) != 8:
                rows.bad(n, f"expected 8 columns 't x y z qx qy qz qw', got {len(cols)}")
                continue
            try:
                t_ns = seconds_text_to_ns(cols[0])
                v = np.array([float(c) for c in cols[1:]])
            except (ValueError, InvalidOperation):
                rows.bad(n, f"non-numeric value in {text[:60]!r}")
                continue
            rows.add(n, t_ns, v[0:3], np.array([v[6], v[3], v[4], v[5]]))
    except UnicodeDecodeError as exc:
        raise TrajectoryError(path, f"not a text file ({exc.reason})") from exc
    finally:
        if handle is not None:
            handle.close()
    if not rows.t_ns and strict:
        raise TrajectoryError(path, "no poses in file")
    return rows.trajectory(name if name is not None else path.stem)


def _open_for_write(target: PathOrFile) -> tuple[IO[str], bool]:
    if isinstance(target, (str, Path)):
        p = Path(target)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p.open("w"), True
    return target, False


def write_tum(target: PathOrFile, traj: Trajectory) -> None:
    """Write ``traj`` as TUM text (stamps in seconds with 9 decimals, quaternion ``qx qy qz qw``)."""
    f, close = _open_for_write(target)
    try:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, p, q in zip(traj.t_ns.tolist(), traj.positions_m, traj.quats_wxyz, strict=True):
            f.write(f"{ns_to_seconds_text(t)} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                    f"{q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}\n")
    finally:
        if close:
            f.close()


def read_kitti(source: PathOrFile, *, times: PathOrFile | None = None, strict: bool = True,
               problems: list[TrajectoryError] | None = None, name: str | None = None) -> Trajectory:
    """Read KITTI poses: 12 numbers per line, the 3x4 row-major ``[R | t]`` of ``T_world_pose``.

    KITTI files carry no time: stamps come from ``times`` (one seconds value per line, as KITTI's
    ``times.txt``) or, without it, are the line index in seconds (0, 1, 2 ... s), which associates two
    KITTI files pose by pose. A rotation that is not orthonormal (beyond 1e-2) is a bad row.
    """
    path, lines, handle = _lines(source)
    rows = _Rows(path, strict, problems)
    stamps: list[int] | None = None
    if times is not None:
        stamps = _read_times(times)
    try:
        k = 0
        for n, text in enumerate(lines, start=1):
            text = text.strip()
            if not text or text.startswith("#"):
                continue
            cols = _split(text)
            if len(cols) != 12:
                rows.bad(n, f"expected 12 columns (3x4 row-major pose), got {len(cols)}")
                continue
            try:
                m = np.array([float(c) for c in cols]).reshape(3, 4)
            except ValueError:
                rows.bad(n, f"non-numeric value in {text[:60]!r}")
                continue
            if not np.all(np.isfinite(m)):
                rows.bad(n, "non-finite value (NaN or inf)")
                continue
            R = m[:, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=QUAT_NORM_TOLERANCE) or np.linalg.det(R) < 0:
                rows.bad(n, "the 3x3 part is not a rotation")
                continue
            if stamps is not None:
                if k >= len(stamps):
                    raise TrajectoryError(path, f"more poses than the {len(stamps)} timestamps of the times file", n)
                t_ns = stamps[k]
            else:
                t_ns = k * NS_PER_S
            k += 1
            rows.add(n, t_ns, m[:, 3].copy(), quat_wxyz_from_rot(R))
    except UnicodeDecodeError as exc:
        raise TrajectoryError(path, f"not a text file ({exc.reason})") from exc
    finally:
        if handle is not None:
            handle.close()
    if stamps is not None and k != len(stamps) and strict:
        raise TrajectoryError(path, f"{k} poses but {len(stamps)} timestamps in the times file")
    if not rows.t_ns and strict:
        raise TrajectoryError(path, "no poses in file")
    return rows.trajectory(name if name is not None else path.stem)


def _read_times(source: PathOrFile) -> list[int]:
    """Stamps (ns) of a KITTI ``times.txt``: one seconds value per line."""
    path, lines, handle = _lines(source)
    out: list[int] = []
    try:
        for n, text in enumerate(lines, start=1):
            text = text.strip()
            if not text or text.startswith("#"):
                continue
            try:
                out.append(seconds_text_to_ns(text.split()[0]))
            except (ValueError, InvalidOperation):
                raise TrajectoryError(path, f"not a time in seconds: {text[:40]!r}", n) from None
    finally:
        if handle is not None:
            handle.close()
    return out


def write_kitti(target: PathOrFile, traj: Trajectory, times: PathOrFile | None = None) -> None:
    """Write ``traj`` as KITTI poses (and, if ``times`` is given, its stamps in seconds, one per line)."""
    f, close = _open_for_write(target)
    try:
        R = rot_from_quat_wxyz(traj.quats_wxyz) if len(traj) else np.zeros((0, 3, 3))
        for Ri, p in zip(R.reshape(-1, 3, 3), traj.positions_m, strict=True):
            m = np.column_stack([Ri, p])
            f.write(" ".join(f"{v:.9e}" for v in m.reshape(-1)) + "\n")
    finally:
        if close:
            f.close()
    if times is not None:
        tf, tclose = _open_for_write(times)
        try:
            for t in traj.t_ns.tolist():
                tf.write(ns_to_seconds_text(t) + "\n")
        finally:
            if tclose:
                tf.close()


def read_euroc(source: PathOrFile, *, strict: bool = True, problems: list[TrajectoryError] | None = None,
               name: str | None = None) -> Trajectory:
    """Read an EuRoC/ASL ground-truth CSV: ``t_ns, px, py, pz, qw, qx, qy, qz[, more columns]``.

    Also reads an fgslam ``groundtruth.csv`` (same first 8 columns, header ``t_ns,...``).
    """
    path, lines, handle = _lines(source)
    rows = _Rows(path, strict, problems)
    try:
        for n, text in enumerate(lines, start=1):
            text = text.strip()
            if not text or text.startswith("#") or text.startswith("t_ns"):
                continue
            cols = [c.strip() for c in text.split(",")]
            if len(cols) < 8:
                rows.bad(n, f"expected at least 8 columns 't_ns, px, py, pz, qw, qx, qy, qz', got {len(cols)}")
                continue
            try:
                t_ns = int(cols[0])
                v = np.array([float(c) for c in cols[1:8]])
            except ValueError:
                rows.bad(n, f"non-numeric value in {text[:60]!r}")
                continue
            rows.add(n, t_ns, v[0:3], v[3:7])
    except UnicodeDecodeError as exc:
        raise TrajectoryError(path, f"not a text file ({exc.reason})") from exc
    finally:
        if handle is not None:
            handle.close()
    if not rows.t_ns and strict:
        raise TrajectoryError(path, "no poses in file")
    return rows.trajectory(name if name is not None else path.stem)


def guess_format(path: str | Path) -> str:
    """``tum``, ``kitti`` or ``euroc`` from the suffix and the first data row's column count."""
    p = Path(path)
    if not p.is_file():
        raise TrajectoryError(p, "missing file")
    with p.open(errors="replace") as f:
        for text in f:
            text = text.strip()
            if not text or text.startswith("#") or text.startswith("t_ns"):
                continue
            n = len(_split(text))
            if n == 12:
                return "kitti"
            if "," in text and n >= 8 and "." not in text.split(",")[0]:
                return "euroc"
            return "tum"
    raise TrajectoryError(p, "no poses in file")


def read_trajectory(path: str | Path, fmt: str | None = None, *, strict: bool = True,
                    problems: list[TrajectoryError] | None = None) -> Trajectory:
    """Read a trajectory file in ``fmt`` (``tum``, ``kitti``, ``euroc``; guessed when ``None``).

    A log folder's ground truth: :func:`fgslam.io.logformat.read_trajectory_or_log` (logs are not this module's).
    """
    p = Path(path)
    if p.is_dir():
        raise TrajectoryError(p, "a folder, not a trajectory file (a log's ground truth: "
                                 "fgslam.io.logformat.read_trajectory_or_log)")
    fmt = fmt or guess_format(p)
    if fmt == "tum":
        return read_tum(p, strict=strict, problems=problems)
    if fmt == "kitti":
        return read_kitti(p, strict=strict, problems=problems)
    if fmt == "euroc":
        return read_euroc(p, strict=strict, problems=problems)
    raise TrajectoryError(p, f"unknown trajectory format {fmt!r} (known: {', '.join(FORMATS)})")


def trajectory_from_poses(t_ns: list[int] | np.ndarray, T_world_body: list[np.ndarray] | np.ndarray,
                          name: str = "") -> Trajectory:
    """A :class:`Trajectory` from stamps and 4x4 ``T_world_body`` matrices."""
    T = np.asarray(T_world_body, dtype=float).reshape(-1, 4, 4)
    q = quat_wxyz_from_rot(T[:, :3, :3]) if len(T) else np.zeros((0, 4))
    return Trajectory(np.asarray(t_ns, dtype=np.int64), T[:, :3, 3], q, name=name)


def poses_from_trajectory(traj: Trajectory) -> np.ndarray:
    """(N, 4, 4) ``T_world_body`` matrices of a trajectory."""
    T = np.tile(np.eye(4), (len(traj), 1, 1))
    if len(traj):
        T[:, :3, :3] = rot_from_quat_wxyz(traj.quats_wxyz)
        T[:, :3, 3] = traj.positions_m
    return T


__all__ = [
    "FORMATS", "guess_format", "ns_to_seconds_text", "poses_from_trajectory", "read_euroc", "read_kitti",
    "read_trajectory", "read_tum", "seconds_text_to_ns", "trajectory_from_poses", "write_kitti", "write_tum",
]
