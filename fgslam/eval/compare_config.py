"""Settings of ``fgslam compare`` (the ``compare`` section of :class:`fgslam.config.Config`).

Kept apart from :mod:`fgslam.eval.compare` so that :mod:`fgslam.config` composes it without importing compare.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CompareConfig:
    """``like_for_like_latency``: the latency model (``none | measured | <seconds>``, see
    :mod:`fgslam.backend.latency`) of compare's like-for-like rows (``isam2``, ``fixed-lag``, ``replace-fe``,
    ``ekf-fe``), in place of ``backend.replay_latency``.

    Default 0.3 s: the thesis's measured visual delay, which the faithful 2016 rows (``replace``, ``ekf``:
    ``replace.visual_delay_s``, ``ekf.visual_delay_s``) keep; so every row's visual input arrives as late, and a
    like-for-like row differs from its neighbour in the front-end (``replace`` vs ``replace-fe``) or in the
    fusion (``replace-fe`` vs ``ekf-fe`` vs ``isam2``), never in the latency. ``measured`` is the other
    defensible choice but changes with the machine's load (not reproducible).
    """

    like_for_like_latency: str | float = 0.3

    def __post_init__(self) -> None:
        from fgslam.backend.latency import parse_latency

        parse_latency(self.like_for_like_latency, "compare.like_for_like_latency")


__all__ = ["CompareConfig"]
