"""Settings of the two methods that are not factor graphs: ``replace`` (the 2016 baseline) and ``ekf``.

They live apart from the methods so that :mod:`fgslam.config` composes them without importing the methods
(which import the runner and :mod:`fgslam.config` back). No gtsam, no numpy: loading a configuration stays cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fgslam.errors import ConfigError


@dataclass(frozen=True)
class ReplaceConfig:
    """Settings of the ``replace`` baseline (the ``replace`` section of :class:`fgslam.config.Config`).

    ``visual_delay_s``: time from an image's capture to its visual pose reaching the fusion;
    ``visual_rate_hz``: rate of the visual poses used (0 = all of them); ``queue_size``: increments kept;
    ``max_visual_age_s``: a visual pose older than this on arrival is dropped.
    """

    visual_delay_s: float = 0.3
    visual_rate_hz: float = 0.0
    queue_size: int = 200
    max_visual_age_s: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.visual_delay_s) and self.visual_delay_s >= 0.0):
            raise ConfigError(f"replace.visual_delay_s: must be >= 0, got {self.visual_delay_s}")
        if not (math.isfinite(self.visual_rate_hz) and self.visual_rate_hz >= 0.0):
            raise ConfigError(f"replace.visual_rate_hz: must be >= 0 (0 = every pose), got {self.visual_rate_hz}")
        if self.queue_size < 1:
            raise ConfigError(f"replace.queue_size: must be >= 1, got {self.queue_size}")
        if not self.max_visual_age_s > 0.0:
            raise ConfigError(f"replace.max_visual_age_s: must be positive, got {self.max_visual_age_s}")


@dataclass(frozen=True)
class EkfConfig:
    """Settings of the ``ekf`` method (the ``ekf`` section of :class:`fgslam.config.Config`).

    Process noise (white, per axis): ``velocity_noise_mps`` (horizontal navdata velocity),
    ``vz_noise_mps``, ``yaw_rate_noise_radps``, each as a density over one second
    (variance ``sigma^2 * dt`` per step); bias random walks ``velocity_bias_rw_mps_per_sqrt_s``,
    ``yaw_rate_bias_rw_radps_per_sqrt_s``; initial bias std ``velocity_bias0_mps``, ``yaw_rate_bias0_radps``.
    Measurements: ``sonar_sigma_m`` (gate ``sonar_gate_chi2``, 1 dof), ``visual_sigma_xy_m``,
    ``visual_sigma_z_m``, ``visual_sigma_yaw_rad`` (gate ``visual_gate_chi2``, 4 dof; 0 = no gate).
    ``visual_delay_s`` / ``visual_rate_hz``: as for ``replace`` (the same visual poses, as late);
    ``history_s``: how far back the state history reaches (older measurements are dropped).

    The defaults are the best of a 54-setting grid (velocity noise 0.02/0.05/0.1 m/s, visual sigma 1/2/5 cm,
    bias random walk 0.001/0.003/0.01, yaw-rate noise 0.002/0.01) on ``square-loop-4m`` seed 0, kept fixed
    for every other log (``benchmarks/compare.py --tune-ekf`` reruns the grid).
    """

    velocity_noise_mps: float = 0.02
    vz_noise_mps: float = 0.05
    # while every navdata vz so far is exactly 0 (real AR.Drone logs do not report it), the vertical velocity is
    # this uncertain: with the reported-vz noise the take-off's climb looked like sonar outliers and was gated
    # out, and catching up later went partly into the x/y velocity biases (TU Delft flight, no camera: 1.55 m
    # ATE, against navdata's 0.20 m; now 0.20 m)
    vz_unreported_noise_mps: float = 0.5
    yaw_rate_noise_radps: float = 0.002
    velocity_bias_rw_mps_per_sqrt_s: float = 0.01
    yaw_rate_bias_rw_radps_per_sqrt_s: float = 0.0005
    velocity_bias0_mps: float = 0.06
    yaw_rate_bias0_radps: float = 0.01
    sonar_sigma_m: float = 0.03
    sonar_gate_chi2: float = 9.0
    use_sonar: bool = True
    visual_sigma_xy_m: float = 0.01
    visual_sigma_z_m: float = 0.05
    visual_sigma_yaw_rad: float = 0.01
    visual_gate_chi2: float = 0.0
    visual_delay_s: float = 0.3
    visual_rate_hz: float = 0.0
    history_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("velocity_noise_mps", "vz_noise_mps", "vz_unreported_noise_mps", "yaw_rate_noise_radps",
                     "sonar_sigma_m", "visual_sigma_xy_m", "visual_sigma_z_m", "visual_sigma_yaw_rad", "history_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"ekf.{name}: must be positive, got {v}")
        for name in ("velocity_bias_rw_mps_per_sqrt_s", "yaw_rate_bias_rw_radps_per_sqrt_s", "velocity_bias0_mps",
                     "yaw_rate_bias0_radps", "sonar_gate_chi2", "visual_gate_chi2", "visual_delay_s",
                     "visual_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"ekf.{name}: must be >= 0, got {v}")


__all__ = ["EkfConfig", "ReplaceConfig"]
