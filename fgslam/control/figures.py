"""The control figures of a flown mission (``RUN/control.json``), from the commands, the mission's events and the
true path (the fake's ``--truth-out``, or the sim loop's).

* ``hold``: per hold step, the true position's RMS error around the setpoint (3-D and horizontal), after the first
  ``settle_s`` of the step (``min(HOLD_SETTLE_S, duration / 4)``: the arrival from the step before is not "holding");
* ``goto``: per goto step, its time, the true path's error against the straight leg from the previous setpoint
  (RMS and max, during the step), the overshoot (how far the true position went past the target along the leg,
  from the step's start until the next goto starts) and the settling time (from the step's start until the true
  position stays within the step's tolerance of the target until that window ends; None if it never does);
* ``command_jerk``: the commanded tilt vector's rate of change times g (m/s^3: a tilt is an acceleration of
  g tan(tilt)), per control tick, during the climb and the steps: RMS, p95 and max; plus the same for gaz (1/s);
* timing: the command period (control ticks), the pose-to-command latency (the estimator's publication of the
  pose used to the command handed to the driver's AT sender, ``publish_to_command_ms``) and the measurement's age
  at the command (``measurement_to_command_ms``: the navdata sample the pose is for, to the command), p50/p95. The
  AT sender adds its own wait until the next 30 ms cycle (0-30 ms) to both.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

HOLD_SETTLE_S = 5.0
G_MPS2 = 9.81
COMMAND_COLUMNS = ("t_s", "phase", "step", "roll", "pitch", "gaz", "yaw", "sp_x_m", "sp_y_m", "sp_z_m",
                   "sp_yaw_rad", "est_x_m", "est_y_m", "est_z_m", "est_yaw_rad", "publish_to_command_ms",
                   "measurement_to_command_ms")


def _pct(v: np.ndarray, q: float) -> float | None:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if len(v) else None


def _rms(v: np.ndarray) -> float | None:
    v = np.asarray(v, dtype=float)
    return float(np.sqrt(np.mean(v ** 2))) if len(v) else None


def truth_at(truth_t_s: np.ndarray, truth_p: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_s, truth_t_s, truth_p[:, k]) for k in range(3)], axis=1)


def step_windows(events: list[dict[str, Any]], t_end_s: float) -> list[dict[str, Any]]:
    """The steps' ``[t0, t1)`` from the runner's events (a step ends where the next phase or step begins)."""
    marks = [e for e in events if e.get("event") in ("step", "land", "done", "abort", "climb", "takeoff")]
    out: list[dict[str, Any]] = []
    for i, e in enumerate(marks):
        if e["event"] != "step":
            continue
        t1 = next((float(m["t_s"]) for m in marks[i + 1:]), t_end_s)
        out.append({**e, "t0_s": float(e["t_s"]), "t1_s": t1})
    return out


def control_figures(commands: dict[str, np.ndarray], events: list[dict[str, Any]], mission: Any,
                    truth_t_s: np.ndarray | None, truth_p: np.ndarray | None, sample_hz: float = 50.0
                    ) -> dict[str, Any]:
    """Every figure of ``control.json`` (see the module docstring); ``commands`` columns as
    :data:`COMMAND_COLUMNS` (``phase`` as strings), times on the truth's clock."""
    t = np.asarray(commands["t_s"], dtype=float)
    phase = np.asarray(commands["phase"])
    out: dict[str, Any] = {"commands": int(len(t))}
    flying = np.isin(phase, ["climb", "step"])
    if len(t) > 1:
        dt = np.diff(t)
        out["command_period_ms_p50"] = _pct(dt * 1e3, 50)
        out["command_period_ms_p95"] = _pct(dt * 1e3, 95)
        out["command_period_ms_max"] = float(dt.max() * 1e3)
    for k in ("publish_to_command_ms", "measurement_to_command_ms"):
        v = np.asarray(commands[k], dtype=float)[flying]
        out[f"{k}_p50"] = _pct(v, 50)
        out[f"{k}_p95"] = _pct(v, 95)
    # command jerk: the commanded tilt's rate times g, while the controller flies
    from fgslam.sim.dynamics import DynamicsConfig

    emax = DynamicsConfig().euler_angle_max_rad
    idx = np.flatnonzero(flying)
    if len(idx) > 2:
        tilt = np.stack([np.asarray(commands["roll"])[idx], np.asarray(commands["pitch"])[idx]], axis=1) * emax
        tt = t[idx]
        gaz = np.asarray(commands["gaz"], dtype=float)[idx]
        d = np.diff(tt)
        ok = (d > 1e-4) & (np.diff(idx) == 1)
        jerk = G_MPS2 * np.linalg.norm(np.diff(tilt, axis=0), axis=1)[ok] / d[ok]
        gaz_rate = np.abs(np.diff(gaz))[ok] / d[ok]
        out["command_jerk_mps3_rms"] = _rms(jerk)
        out["command_jerk_mps3_p95"] = _pct(jerk, 95)
        out["command_jerk_mps3_max"] = float(jerk.max()) if len(jerk) else None
        out["command_gaz_rate_per_s_rms"] = _rms(gaz_rate)
    t_end = float(t[-1]) if len(t) else 0.0
    windows = step_windows(events, t_end)
    out["steps_flown"] = len(windows)
    if truth_t_s is None or truth_p is None or len(truth_t_s) < 2:
        out["truth"] = False
        return out
    out["truth"] = True
    steps = list(mission.steps)
    holds: list[dict[str, Any]] = []
    gotos: list[dict[str, Any]] = []
    for w_i, w in enumerate(windows):
        k = int(w["step"])
        s = steps[k]
        target = np.array(s.setpoint[:3])
        t0, t1 = w["t0_s"], w["t1_s"]
        if s.kind == "hold":
            settle = min(HOLD_SETTLE_S, s.duration_s / 4)
            ts = np.arange(t0 + settle, t1, 1.0 / sample_hz)
            if len(ts) < 2:
                continue
            e = truth_at(truth_t_s, truth_p, ts) - target
            holds.append({"step": k, "t0_s": t0, "duration_s": t1 - t0, "settle_s": settle,
                          "rms_m": _rms(np.linalg.norm(e, axis=1)), "rms_xy_m": _rms(np.linalg.norm(e[:, :2], axis=1)),
                          "rms_z_m": _rms(e[:, 2]), "max_m": float(np.linalg.norm(e, axis=1).max())})
        else:
            prev = steps[k - 1].setpoint[:3] if k > 0 else (0.0, 0.0, mission.takeoff_height_m)
            a = np.asarray(prev, dtype=float)
            ab = target - a
            L = float(np.linalg.norm(ab))
            ts = np.arange(t0, t1, 1.0 / sample_hz)
            if len(ts) < 2:
                continue
            p = truth_at(truth_t_s, truth_p, ts)
            u = ab / L if L > 0 else np.zeros(3)
            s_along = np.clip((p - a) @ u, 0.0, L) if L > 0 else np.zeros(len(p))
            path_err = np.linalg.norm(p - (a + np.outer(s_along, u)), axis=1)
            # the window for overshoot and settling: until the next goto starts (the hold after it included)
            t_win = next((x["t0_s"] for x in windows[w_i + 1:] if steps[int(x["step"])].kind == "goto"),
                         windows[-1]["t1_s"])
            tw = np.arange(t0, max(t_win, t0 + 2.0 / sample_hz), 1.0 / sample_hz)
            pw = truth_at(truth_t_s, truth_p, tw)
            over = float(max(0.0, np.max((pw - target) @ u))) if L > 0 else 0.0
            dist = np.linalg.norm(pw - target, axis=1)
            outside = np.flatnonzero(dist > s.tolerance_m)
            if len(outside) == 0:
                settling: float | None = 0.0
            elif outside[-1] == len(dist) - 1:
                settling = None
            else:
                settling = float(tw[outside[-1] + 1] - t0)
            gotos.append({"step": k, "t0_s": t0, "time_s": t1 - t0, "leg_m": L,
                          "path_error_rms_m": _rms(path_err), "path_error_max_m": float(path_err.max()),
                          "overshoot_m": over, "settling_time_s": settling,
                          "final_error_m": float(dist[-1])})
    out["hold"] = holds
    out["goto"] = gotos
    if holds:
        w = np.array([h["duration_s"] - h["settle_s"] for h in holds])
        out["hold_rms_m"] = float(np.sqrt(np.sum(w * np.array([h["rms_m"] for h in holds]) ** 2) / w.sum()))
        out["hold_rms_xy_m"] = float(np.sqrt(np.sum(w * np.array([h["rms_xy_m"] for h in holds]) ** 2) / w.sum()))
    if gotos:
        out["path_error_rms_m"] = float(np.sqrt(np.mean([g["path_error_rms_m"] ** 2 for g in gotos])))
        out["path_error_max_m"] = float(max(g["path_error_max_m"] for g in gotos))
        out["overshoot_max_m"] = float(max(g["overshoot_m"] for g in gotos))
        st = [g["settling_time_s"] for g in gotos]
        out["settling_time_s_max"] = None if any(v is None for v in st) else float(max(st))  # type: ignore[type-var]
        out["goto_time_s_total"] = float(sum(g["time_s"] for g in gotos))
    return out


def read_commands(path: Any) -> dict[str, np.ndarray]:
    """``RUN/commands.csv`` as columns (``phase`` as strings)."""
    import csv

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, np.ndarray] = {}
    for k in COMMAND_COLUMNS:
        vals = [r.get(k, "") for r in rows]
        if k == "phase":
            cols[k] = np.asarray(vals, dtype=object)
        else:
            cols[k] = np.asarray([float(v) if v not in ("", "None") else math.nan for v in vals], dtype=float)
    return cols


__all__ = ["COMMAND_COLUMNS", "control_figures", "read_commands", "step_windows", "truth_at"]
