"""One latency model for every method's visual input (issue 21, "like for like").

A visual measurement (an image for the smoothers, a visual pose for ``replace`` / ``ekf``) is usable only from its
image's capture time ``t_c`` plus a latency ``L``. The model is a setting, ``none | measured | <seconds>``:

* ``none``: ``L = 0`` (the image is used at its capture time, as replay did before this model; not causal);
* ``<seconds>``: a configured delay, the same for every frame (deterministic: what tests and ``compare`` use);
* ``measured``: the wall time the front-end took in this run. A single front-end works its frames in order, so
  frame k's result is ready at ``a_k = max(t_c_k, a_{k-1}) + w_k`` (``w_k`` its measured time; a frame that comes
  while the previous one is still being tracked waits for it). Not deterministic: it depends on the machine's load.

Where it applies: ``backend.replay_latency`` (default ``none``, today's ``fgslam replay`` results) for the new
front-end's output in replay (``isam2``, ``fixed-lag``: :class:`LatentStream`; ``replace-fe``, ``ekf-fe``:
:func:`arrival_times`); ``compare.like_for_like_latency`` (default 0.3 s) for compare's like-for-like rows. The
2016 rows (``replace``, ``ekf``) keep ``replace.visual_delay_s`` / ``ekf.visual_delay_s`` (0.3 s, the thesis's
measurement), so at the defaults every visual input in a compare table arrives 0.3 s after its capture.

For ``isam2`` / ``fixed-lag`` with ``measured``, ``w_k`` is the wall time of the estimator's previous camera step
(front-end tracking *and* the smoother's update, measured in this run): a replay runs front-end and update in one
thread, so an image's own cost is known only after it has been processed, one frame too late to schedule it.
No image is fused before ``t_c`` either way. This module imports no numpy or gtsam (configs validate through it).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from fgslam.errors import ConfigError

LATENCY_MODES = ("none", "measured", "fixed")


@dataclass(frozen=True)
class Latency:
    """A parsed latency setting: ``mode`` (``none``, ``measured`` or ``fixed``) and, when fixed, ``seconds``."""

    mode: str = "none"
    seconds: float = 0.0

    @property
    def active(self) -> bool:
        """Whether visual input is delayed at all (``none`` and a fixed 0 s are not)."""
        return self.mode == "measured" or (self.mode == "fixed" and self.seconds > 0)

    def describe(self) -> dict[str, Any]:
        """What ``compare.json`` records: ``{"mode": ..., "seconds": ...}`` (seconds None unless fixed)."""
        return {"mode": self.mode, "seconds": self.seconds if self.mode == "fixed" else None}

    def __str__(self) -> str:
        return f"{self.seconds:g} s" if self.mode == "fixed" else self.mode


def parse_latency(spec: str | float | int | Latency, key: str = "latency") -> Latency:
    """``"none"``, ``"measured"``, a number of seconds >= 0 (or its string, ``"0.3"``) -> :class:`Latency`."""
    if isinstance(spec, Latency):
        return spec
    if isinstance(spec, bool):
        raise ConfigError(f"{key}: expected none, measured or a delay in seconds, got {spec!r}")
    if isinstance(spec, str):
        s = spec.strip().lower()
        if s in ("none", "measured"):
            return Latency(s)
        try:
            value = float(s.removesuffix("s").strip())
        except ValueError:
            raise ConfigError(f"{key}: expected none, measured or a delay in seconds, got {spec!r}") from None
    else:
        value = float(spec)
    if not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{key}: a delay must be >= 0 s, got {spec!r}")
    return Latency("fixed", value)


def arrival_times(t_ns: Sequence[int], latency: Latency, measured_s: Sequence[float] | None = None) -> list[int]:
    """When each frame's visual output becomes usable: ``t_c + L`` (fixed), ``t_c`` (none) or the in-order
    front-end queue of the module docstring (measured, ``measured_s[k]`` the wall time frame k took)."""
    if latency.mode == "none":
        return [int(t) for t in t_ns]
    if latency.mode == "fixed":
        d = int(round(latency.seconds * 1e9))
        return [int(t) + d for t in t_ns]
    if measured_s is None or len(measured_s) != len(t_ns):
        raise ValueError("measured latency needs one wall time per frame")
    out: list[int] = []
    ready = -(1 << 62)
    for t, w in zip(t_ns, measured_s, strict=True):
        ready = max(int(t), ready) + int(round(float(w) * 1e9))
        out.append(ready)
    return out


class LatentStream:
    """A replay's merged measurement stream with every camera image delivered at ``t_c + L`` instead of ``t_c``.

    The image keeps its capture time (its factors land there: the estimator handles late images); it is delivered
    just before the first other measurement stamped at or after its arrival time (images stay in capture order),
    and the ones still held at the end of the stream after the last one. With ``measured``, call
    :meth:`record_camera_step` with each camera step's wall time (``run_estimator`` does).
    """

    def __init__(self, latency: Latency) -> None:
        self.latency = latency
        self._last_step_s = 0.0
        self._ready_ns = -(1 << 62)
        self.delays_s: list[float] = []  # each delivered image: arrival - capture

    def record_camera_step(self, wall_s: float) -> None:
        """The wall time the estimator took on its latest camera measurement (front-end + update)."""
        self._last_step_s = float(wall_s)

    def _arrival(self, t_ns: int) -> int:
        if self.latency.mode == "fixed":
            return int(t_ns) + int(round(self.latency.seconds * 1e9))
        if self.latency.mode == "measured":
            self._ready_ns = max(int(t_ns), self._ready_ns) + int(round(self._last_step_s * 1e9))
            return self._ready_ns
        return int(t_ns)

    def stream(self, measurements: Iterable[Any], is_camera: Callable[[Any], bool]) -> Iterator[Any]:
        held: list[tuple[int, Any]] = []
        for m in measurements:
            if is_camera(m):
                due = max(self._arrival(int(m.t_ns)), held[-1][0] if held else -(1 << 62))
                held.append((due, m))
                continue
            while held and held[0][0] <= m.t_ns:
                due, img = held.pop(0)
                self.delays_s.append((due - int(img.t_ns)) / 1e9)
                yield img
            yield m
        for due, img in held:
            self.delays_s.append((due - int(img.t_ns)) / 1e9)
            yield img

    def stats(self) -> dict[str, Any]:
        """``visual_latency_s_p50`` / ``_max`` of the delivered images (the delay their factors waited)."""
        if not self.delays_s:
            return {}
        d = sorted(self.delays_s)
        return {"visual_latency_s_p50": d[len(d) // 2], "visual_latency_s_max": d[-1]}


__all__ = ["LATENCY_MODES", "Latency", "LatentStream", "arrival_times", "parse_latency"]
