"""PNG plots of a comparison (matplotlib, Agg backend): what ``fgslam compare`` draws.

* ``top_view.png``: every trajectory seen from above, with the ground truth;
* ``timeseries_<method>.png``: x, y, z and yaw over time of one fused method, with the navdata dead reckoning
  (red), the visual poses (yellow) and the ground truth (black), like the thesis's Figures 5.9-5.10;
* ``position_error.png``: the position error of every method over time;
* ``ate.png``: a bar chart of the ATE RMSE (anchored and SE(3)-aligned) per method.

With ground truth, every estimate is *anchored* (its first pose put on the ground truth's pose at that time),
as ``ate_rmse_m`` is computed; without, the trajectories are drawn as they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fgslam.types import Trajectory

METHOD_COLOURS: dict[str, str] = {
    "isam2": "tab:blue", "fixed-lag": "tab:purple", "replace": "tab:orange", "ekf": "tab:green",
    "vo": "goldenrod", "navdata": "tab:red",
}
_FALLBACK_COLOURS = ("tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def colour(name: str, k: int = 0) -> str:
    """The colour of a method in every plot."""
    return METHOD_COLOURS.get(name, _FALLBACK_COLOURS[k % len(_FALLBACK_COLOURS)])


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def anchored(traj: Trajectory, gt: Trajectory | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t_s, positions_m (N, 3), yaw_rad (N,))`` of ``traj``, anchored on ``gt`` at its first stamp if given."""
    from fgslam.io.tum import poses_from_trajectory

    T = poses_from_trajectory(traj)
    if gt is not None and len(gt) and len(traj):
        from fgslam.eval.metrics import interpolate

        t0 = int(np.clip(traj.t_ns[0], gt.t_ns[0], gt.t_ns[-1]))
        T_g0 = poses_from_trajectory(interpolate(gt, np.array([t0])))[0]
        T = (T_g0 @ np.linalg.inv(T[0]))[None] @ T
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    return traj.t_s, T[:, :3, 3], yaw


def _t0_s(trajs: list[Trajectory]) -> float:
    starts = [t.t_ns[0] for t in trajs if len(t)]
    return float(min(starts) / 1e9) if starts else 0.0


def plot_top_view(trajs: dict[str, Trajectory], gt: Trajectory | None, path: Path) -> Path:
    """Every trajectory from above (x, y in m), with the ground truth."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 6.5), constrained_layout=True)
    if gt is not None:
        ax.plot(gt.positions_m[:, 0], gt.positions_m[:, 1], "k--", lw=2.0, label="ground truth")
    for k, (name, tr) in enumerate(trajs.items()):
        _, p, _ = anchored(tr, gt)
        style = dict(ls="none", marker=".", ms=3) if name == "vo" else dict(lw=1.3)
        ax.plot(p[:, 0], p[:, 1], color=colour(name, k), label=name, **style)
        ax.plot(p[-1, 0], p[-1, 1], marker="x", color=colour(name, k), ms=8, mew=2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize=9)
    ax.set_title("Top view (x marks the end)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_timeseries(name: str, fused: Trajectory, gt: Trajectory | None, path: Path,
                    navdata: Trajectory | None = None, visual: Trajectory | None = None) -> Path:
    """x, y, z [m] and yaw [deg] over time of ``fused`` with navdata, visual poses and ground truth."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(9, 9.5), sharex=True, constrained_layout=True)
    t0 = _t0_s([t for t in (fused, navdata, visual, gt) if t is not None])
    curves: list[tuple[str, Trajectory, dict[str, Any]]] = []
    if gt is not None:
        curves.append(("ground truth", gt, dict(color="k", ls="--", lw=1.6)))
    if navdata is not None and name != "navdata":
        curves.append(("navdata", navdata, dict(color="tab:red", lw=1.0)))
    if visual is not None and name != "vo":
        curves.append(("visual (vo)", visual, dict(color="gold", ls="none", marker=".", ms=3.5)))
    fused_style = dict(ls="none", marker=".", ms=3.5) if name == "vo" else dict(lw=1.3)
    curves.append((f"fused ({name})", fused, dict(color="tab:blue", **fused_style)))
    for label, tr, style in curves:
        if len(tr) == 0:
            continue
        t_s, p, yaw = anchored(tr, gt) if tr is not gt else (tr.t_s, tr.positions_m, anchored(tr, None)[2])
        for k in range(3):
            axes[k].plot(t_s - t0, p[:, k], label=label, **style)
        axes[3].plot(t_s - t0, np.degrees(np.unwrap(yaw)), label=label, **style)
    for ax, lab in zip(axes, ("x [m]", "y [m]", "z [m]", "yaw [deg]"), strict=True):
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.4)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", fontsize=9, ncol=len(curves))
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{name}: pose over time (navdata red, visual yellow, fused blue)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def position_errors(traj: Trajectory, gt: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s, error_m)``: anchored position error at the estimate's stamps inside the ground truth's span."""
    from fgslam.eval.metrics import anchor_to_first, associate

    e, g = associate(traj, gt)
    p = anchor_to_first(e, g)
    return e.t_s, np.linalg.norm(p - g.positions_m, axis=1)


def plot_errors(trajs: dict[str, Trajectory], gt: Trajectory, path: Path) -> Path:
    """Position error [m] of every method over time (log scale when the errors span decades)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.8), constrained_layout=True)
    t0 = _t0_s([gt])
    every: list[np.ndarray] = []
    for k, (name, tr) in enumerate(trajs.items()):
        if len(tr) < 2:
            continue
        t_s, err = position_errors(tr, gt)
        every.append(err)
        style = dict(ls="none", marker=".", ms=3) if name == "vo" else dict(lw=1.2)
        ax.plot(t_s - t0, err, color=colour(name, k), label=name, **style)
    ax.set_yscale("log")
    positive = np.concatenate(every)[np.concatenate(every) > 0] if every else np.zeros(0)
    if len(positive):
        # the anchored error is 0 at the first pose: start the axis at the errors that matter
        ax.set_ylim(bottom=max(1e-4, 0.5 * float(np.percentile(positive, 2))))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error [m] (log)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    ax.set_title("Position error over time (anchored on the ground truth's first pose)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_ate_bars(metrics: dict[str, dict[str, Any]], path: Path) -> Path:
    """Bar chart of ``ate_rmse_m`` (anchored) and ``ate_rmse_se3_m`` per method."""
    plt = _pyplot()
    names = [n for n, m in metrics.items() if m.get("ate_rmse_m") is not None]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(names) + 2), 4.5), constrained_layout=True)
    x = np.arange(len(names))
    w = 0.38
    anchored_m = [metrics[n]["ate_rmse_m"] for n in names]
    se3_m = [metrics[n].get("ate_rmse_se3_m") or 0.0 for n in names]
    bars = ax.bar(x - w / 2, anchored_m, w, color=[colour(n, k) for k, n in enumerate(names)],
                  label="ATE RMSE, anchored")
    ax.bar(x + w / 2, se3_m, w, color=[colour(n, k) for k, n in enumerate(names)], alpha=0.45, hatch="//",
           label="ATE RMSE, SE(3)-aligned")
    for b, v in zip(bars, anchored_m, strict=True):
        ax.annotate(f"{100 * v:.1f} cm", (b.get_x() + b.get_width() / 2, v), ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, names)
    positive = [v for v in anchored_m + se3_m if v > 0]
    if positive and max(positive) > 20 * min(positive):
        ax.set_yscale("log")
        ax.set_ylabel("ATE RMSE [m] (log)")
    else:
        ax.set_ylabel("ATE RMSE [m]")
    ax.grid(True, axis="y", alpha=0.4)
    ax.legend(loc="best", fontsize=9)
    ax.set_title("Absolute trajectory error")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(out_dir: str | Path, trajs: dict[str, Trajectory], gt: Trajectory | None,
                metrics: dict[str, dict[str, Any]], navdata: Trajectory | None = None,
                visual: Trajectory | None = None) -> list[Path]:
    """Draw every plot of a comparison into ``out_dir``; returns the PNG paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    drawn = {n: t for n, t in trajs.items() if len(t) > 0}
    paths = [plot_top_view(drawn, gt, out / "top_view.png")]
    for name, tr in drawn.items():
        paths.append(plot_timeseries(name, tr, gt, out / f"timeseries_{name}.png", navdata=navdata, visual=visual))
    if gt is not None:
        paths.append(plot_errors(drawn, gt, out / "position_error.png"))
        if any(m.get("ate_rmse_m") is not None for m in metrics.values()):
            paths.append(plot_ate_bars(metrics, out / "ate.png"))
    return paths


__all__ = ["METHOD_COLOURS", "anchored", "colour", "plot_ate_bars", "plot_errors", "plot_timeseries",
           "plot_top_view", "position_errors", "write_plots"]
