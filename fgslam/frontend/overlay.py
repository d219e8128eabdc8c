"""Overlay of the front-end's tracks on the images: an MP4 (``cv2.VideoWriter``) or, if no MP4 encoder works
headless, a PNG strip of every ``strip_every``-th frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fgslam.frontend.frontend import FrameResult, TrackingState

_STATE_COLOURS = {TrackingState.OK: (0, 200, 0), TrackingState.LOST: (0, 0, 255),
                  TrackingState.RELOCALISED: (255, 160, 0), TrackingState.REINITIALISED: (0, 200, 255),
                  TrackingState.INITIALISING: (200, 200, 200)}


def draw_tracks(image: np.ndarray, result: FrameResult, previous: dict[int, np.ndarray]) -> np.ndarray:
    """A BGR copy of ``image`` with the tracks (green: landmarks, yellow: not yet mapped), their last motion,
    the target outline (magenta) and the tracking state."""
    img = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    mapped = set(result.obs_ids.tolist())
    for lid, (u, v) in zip(result.track_ids.tolist(), result.tracks_uv_px, strict=True):
        colour = (0, 220, 0) if lid in mapped else (0, 220, 220)
        p = (int(round(u)), int(round(v)))
        if lid in previous:
            q = previous[lid]
            cv2.line(img, (int(round(q[0])), int(round(q[1]))), p, (255, 120, 0), 1, cv2.LINE_AA)
        cv2.circle(img, p, 2, colour, -1, cv2.LINE_AA)
    if result.target is not None:
        cv2.polylines(img, [np.round(result.target.corners_px).astype(np.int32)], True, (255, 0, 255), 2)
    text = f"{result.state.value} tracks {len(result.track_ids)} {'KF' if result.is_keyframe else ''}"
    cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, _STATE_COLOURS[result.state], 2, cv2.LINE_AA)
    return img


class OverlayWriter:
    """Collects overlay frames; :meth:`close` returns the written file (``tracks.mp4`` or ``tracks.png``)."""

    def __init__(self, out_dir: str | Path, fps: float = 30.0, strip_every: int = 30) -> None:
        self.out_dir = Path(out_dir)
        self.fps = fps
        self.strip_every = strip_every
        self._writer: cv2.VideoWriter | None = None
        self._strip: list[np.ndarray] = []
        self._previous: dict[int, np.ndarray] = {}
        self._count = 0
        self._mp4_failed = False

    def add(self, image: np.ndarray, result: FrameResult) -> None:
        """Draw one frame and append it."""
        frame = draw_tracks(image, result, self._previous)
        self._previous = {int(i): uv for i, uv in zip(result.track_ids, result.tracks_uv_px, strict=True)}
        if self._writer is None and not self._mp4_failed:
            h, w = frame.shape[:2]
            writer = cv2.VideoWriter(str(self.out_dir / "tracks.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                     (w, h))
            if writer.isOpened():
                self._writer = writer
            else:
                self._mp4_failed = True
        if self._writer is not None:
            self._writer.write(frame)
        elif self._count % self.strip_every == 0:
            self._strip.append(cv2.resize(frame, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
        self._count += 1

    def close(self) -> Path | None:
        """Finish the file; returns its path (None if no frame was added)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            return self.out_dir / "tracks.mp4"
        if not self._strip:
            return None
        rows = [np.hstack(self._strip[i : i + 4] + [np.zeros_like(self._strip[0])] * (4 - len(self._strip[i : i + 4])))
                for i in range(0, len(self._strip), 4)]
        path = self.out_dir / "tracks.png"
        cv2.imwrite(str(path), np.vstack(rows))
        return path
