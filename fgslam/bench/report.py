"""The results of a bench suite: ``results.parquet`` / ``results.csv`` (one row per cell), ``summary.md`` (per
method and group: mean, median and a 95 % interval of the metric and of its ratio to the baseline method) and
two plots (the metric's distribution per method; the ratio with its intervals), matplotlib on the Agg backend.

The 95 % interval is a percentile bootstrap of the mean (2000 resamples, a fixed seed, so a summary is
reproducible); with one value it is that value.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from fgslam.bench.suite import Suite

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
# the columns that say which cell a row is (the rest are its metrics and how it ran)
KEY_COLUMNS: tuple[str, ...] = ("cell_id", "suite", "log", "log_kind", "seed", "method", "overrides", "group")
# the columns of how a cell ran, not of what it measured (left out when two runs' tables are compared)
RUN_COLUMNS: tuple[str, ...] = ("cell_wall_s", "overhead_s", "host", "pid", "engine", "fgslam_version", "attempts",
                                "log_path")


def _arrow_type(values: list[Any]) -> Any:
    """One column's type: bool, int64 or float64 when every non-null value is one, else string."""
    import pyarrow as pa

    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return pa.bool_()
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return pa.int64()
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
        return pa.float64()
    return pa.string()


def to_table(rows: list[dict[str, Any]]) -> Any:
    """The rows as one pyarrow Table: every key of any row a column (missing: null), in first-seen order."""
    import pyarrow as pa

    columns: dict[str, None] = {}
    for r in rows:
        columns.update(dict.fromkeys(r))
    arrays, names = [], []
    for c in columns:
        values = [r.get(c) for r in rows]
        tp = _arrow_type(values)
        if tp == pa.string():
            values = [None if v is None else v if isinstance(v, str) else json.dumps(v, default=str)
                      for v in values]
        elif tp == pa.float64():
            values = [None if v is None else float(v) for v in values]
        arrays.append(pa.array(values, type=tp))
        names.append(c)
    return pa.Table.from_arrays(arrays, names=names)


def write_tables(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """``out/results.parquet`` and ``out/results.csv``."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    table = to_table(rows)
    pq.write_table(table, out / "results.parquet")
    pacsv.write_csv(table, out / "results.csv")
    return [out / "results.parquet", out / "results.csv"]


def interval(values: list[float]) -> dict[str, float | int | None]:
    """n, mean, median and the bootstrap 95 % interval of the mean of ``values``."""
    import numpy as np

    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return {"n": 0, "mean": None, "median": None, "lo": None, "hi": None}
    if len(v) == 1:
        lo = hi = float(v[0])
    else:
        rng = np.random.default_rng(BOOTSTRAP_SEED)
        means = v[rng.integers(0, len(v), size=(BOOTSTRAP_RESAMPLES, len(v)))].mean(axis=1)
        lo, hi = (float(q) for q in np.percentile(means, [2.5, 97.5]))
    return {"n": len(v), "mean": float(v.mean()), "median": float(np.median(v)), "lo": lo, "hi": hi}


def cluster_interval(groups: list[list[float]], resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                     level: float = 0.95) -> dict[str, float | int | None]:
    """The mean of every value of ``groups`` (one list per flight, one value per sim seed) and a two-stage
    percentile bootstrap interval of it: each resample draws the flights with replacement, then within each drawn
    flight its values with replacement, and takes the mean of all drawn values. The flight is the unit that is
    resampled first because a flight's seeds are not independent of each other (the same path, the same hard
    parts). A fixed ``seed``: the same numbers give the same interval. Non-finite values are left out."""
    import numpy as np

    clean = [[float(x) for x in g if x is not None and math.isfinite(x)] for g in groups]
    clean = [g for g in clean if g]
    n = sum(len(g) for g in clean)
    if n == 0:
        return {"n_flights": 0, "n": 0, "mean": None, "median": None, "lo": None, "hi": None}
    flat = np.concatenate([np.asarray(g) for g in clean])
    lens = np.array([len(g) for g in clean])
    m = np.full((len(clean), int(lens.max())), np.nan)
    for i, g in enumerate(clean):
        m[i, :len(g)] = g
    rng = np.random.default_rng(seed)
    fi = rng.integers(0, len(clean), size=(resamples, len(clean)))  # the flights of each resample
    k = lens[fi]  # (B, F): how many values each drawn flight has
    si = np.floor(rng.random((resamples, len(clean), m.shape[1])) * k[..., None]).astype(int)
    valid = np.arange(m.shape[1])[None, None, :] < k[..., None]
    vals = m[fi[..., None], si]
    means = np.where(valid, vals, 0.0).sum(axis=(1, 2)) / valid.sum(axis=(1, 2))
    alpha = 100.0 * (1.0 - level) / 2.0
    lo, hi = (float(q) for q in np.percentile(means, [alpha, 100.0 - alpha]))
    return {"n_flights": len(clean), "n": n, "mean": float(flat.mean()), "median": float(np.median(flat)),
            "lo": lo, "hi": hi}


def ratios(rows: list[dict[str, Any]], metric: str, baseline: str) -> list[dict[str, Any]]:
    """Per cell of a method other than ``baseline``: metric(cell) / metric(the baseline's cell on the same log,
    seed and overrides), with the cell's group and method; pairs without both values are left out."""
    base: dict[tuple[Any, ...], float] = {}
    for r in rows:
        if r["method"] == baseline and not r.get("error") and isinstance(r.get(metric), int | float):
            base[(r["log"], r["seed"], r["overrides"])] = float(r[metric])
    out = []
    for r in rows:
        if r["method"] == baseline or r.get("error") or not isinstance(r.get(metric), int | float):
            continue
        b = base.get((r["log"], r["seed"], r["overrides"]))
        if b:
            out.append({"group": r["group"], "method": r["method"], "ratio": float(r[metric]) / b})
    return out


def _fmt(x: Any) -> str:
    return "-" if x is None else f"{x:.4g}"


def _stat_table(title_col: str, stats: list[tuple[str, str, dict[str, Any]]]) -> list[str]:
    lines = [f"| {title_col} | method | n | mean | median | 95 % interval of the mean |", "|---|---|---|---|---|---|"]
    for group, method, s in stats:
        ci = "-" if s["lo"] is None else f"{_fmt(s['lo'])} .. {_fmt(s['hi'])}"
        lines.append(f"| {group} | {method} | {s['n']} | {_fmt(s['mean'])} | {_fmt(s['median'])} | {ci} |")
    return lines


def summary_markdown(rows: list[dict[str, Any]], suite: Suite) -> str:
    """The text of ``summary.md``."""
    metric, baseline = suite.metric, suite.baseline
    ok = [r for r in rows if not r.get("error")]
    failed = [r for r in rows if r.get("error")]
    lines = [f"# bench: {suite.name}", "",
             f"{len(rows)} cells ({len(ok)} ok, {len(failed)} failed): {len(suite.logs)} logs x "
             f"{len(suite.methods)} methods" + (f" x {len(rows) // max(1, len(suite.logs) * len(suite.methods))} "
                                                "override sets" if suite.grid else "")
             + f". Metric `{metric}`; ratios to `{baseline}` on the same log, seed and overrides. The 95 % "
             f"interval is a bootstrap of the mean ({BOOTSTRAP_RESAMPLES} resamples).", ""]
    by_gm: dict[tuple[str, str], list[float]] = defaultdict(list)
    by_m: dict[str, list[float]] = defaultdict(list)
    for r in ok:
        v = r.get(metric)
        if isinstance(v, int | float):
            by_gm[(r["group"], r["method"])].append(float(v))
            by_m[r["method"]].append(float(v))
    groups = list(dict.fromkeys(r["group"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    lines += [f"## `{metric}` per method", ""]
    lines += _stat_table("logs", [("all", m, interval(by_m[m])) for m in methods if by_m[m]]) + [""]
    lines += [f"## `{metric}` per group and method", ""]
    lines += _stat_table("group", [(g, m, interval(by_gm[(g, m)])) for g in groups for m in methods
                                   if by_gm[(g, m)]]) + [""]
    rat = ratios(rows, metric, baseline)
    if rat:
        r_gm: dict[tuple[str, str], list[float]] = defaultdict(list)
        r_m: dict[str, list[float]] = defaultdict(list)
        for x in rat:
            r_gm[(x["group"], x["method"])].append(x["ratio"])
            r_m[x["method"]].append(x["ratio"])
        lines += [f"## `{metric}` ratio to `{baseline}`", ""]
        lines += _stat_table("group", [("all", m, interval(r_m[m])) for m in methods if r_m[m]]
                             + [(g, m, interval(r_gm[(g, m)])) for g in groups for m in methods
                                if r_gm[(g, m)]]) + [""]
    if failed:
        lines += ["## Failed cells", "", "| cell | attempts | error |", "|---|---|---|"]
        lines += [f"| {r['cell_id']} | {r.get('attempts')} | {str(r['error']).replace('|', '/')} |" for r in failed]
        lines.append("")
    return "\n".join(lines)


def write_plots(rows: list[dict[str, Any]], suite: Suite, out: Path) -> list[Path]:
    """``out/<metric>_by_method.png`` (every cell's value per method) and ``out/ratio_to_<baseline>.png`` (the
    mean ratio per group and method with its 95 % interval)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    metric, baseline = suite.metric, suite.baseline
    methods = list(dict.fromkeys(r["method"] for r in rows))
    values = {m: [float(r[metric]) for r in rows if r["method"] == m and not r.get("error")
                  and isinstance(r.get(metric), int | float)] for m in methods}
    methods = [m for m in methods if values[m]]
    files: list[Path] = []
    if methods:
        fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(methods) + 2), 4))
        ax.boxplot([values[m] for m in methods], showfliers=False)
        rng = np.random.default_rng(0)
        for i, m in enumerate(methods, start=1):
            ax.plot(i + rng.uniform(-0.15, 0.15, len(values[m])), values[m], ".", alpha=0.6)
        ax.set_xticks(range(1, len(methods) + 1), methods)
        if all(v > 0 for m in methods for v in values[m]):
            ax.set_yscale("log")
        ax.set_ylabel(metric)
        ax.set_title(f"{suite.name}: {metric} per method ({sum(len(v) for v in values.values())} cells)")
        fig.tight_layout()
        files.append(out / f"{metric}_by_method.png")
        fig.savefig(files[-1], dpi=100)
        plt.close(fig)
    rat = ratios(rows, metric, baseline)
    if rat:
        groups = ["all", *dict.fromkeys(x["group"] for x in rat)]
        others = list(dict.fromkeys(x["method"] for x in rat))
        fig, ax = plt.subplots(figsize=(7, max(3.0, 0.35 * len(groups) * len(others) + 1.5)))
        y = 0
        ticks, labels = [], []
        for g in groups:
            for j, m in enumerate(others):
                s = interval([x["ratio"] for x in rat if x["method"] == m and (g == "all" or x["group"] == g)])
                if s["mean"] is None:
                    continue
                mean, lo, hi = float(s["mean"]), float(s["lo"] or 0.0), float(s["hi"] or 0.0)
                err = [[mean - lo], [hi - mean]]
                ax.errorbar([mean], [y], xerr=err, fmt="o", color=f"C{j}", label=m if g == "all" else None)
                ticks.append(y)
                labels.append(f"{g} ({m})" if len(others) > 1 else g)
                y -= 1
        ax.axvline(1.0, color="0.5", lw=0.8)
        ax.set_yticks(ticks, labels)
        ax.set_xlabel(f"{metric} / {metric}({baseline}): mean and 95 % interval")
        if len(others) > 1:
            ax.legend()
        fig.tight_layout()
        files.append(out / f"ratio_to_{baseline}.png")
        fig.savefig(files[-1], dpi=100)
        plt.close(fig)
    return files


def write_report(rows: list[dict[str, Any]], suite: Suite, out: Path) -> list[Path]:
    """The tables, ``summary.md`` and the plots; the files written."""
    files = write_tables(rows, out)
    (out / "summary.md").write_text(summary_markdown(rows, suite))
    files.append(out / "summary.md")
    files += write_plots(rows, suite, out)
    return files


def metric_table(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per cell id, what the cell measured and whether it failed: the row without how it ran (times, host, pid,
    engine, attempts) and without the metrics that are times (``*wall*``, ``*_ms*``)."""
    def measured(k: str) -> bool:
        return k not in RUN_COLUMNS and "wall" not in k and "_ms" not in k and not k.endswith("_us_per_output")

    # an error as whether there was one: its text names a pid, and a killed worker reads differently per engine
    return {r["cell_id"]: {**{k: v for k, v in r.items() if measured(k) and k not in ("error", "first_error")},
                           "failed": bool(r.get("error")), "retried": bool(r.get("first_error"))} for r in rows}


def table_differences(a: list[dict[str, Any]], b: list[dict[str, Any]], tol: float = 1e-9) -> list[str]:
    """Where two runs' metric tables differ (numbers by more than ``tol``, relative to their size above 1)."""
    ta, tb = metric_table(a), metric_table(b)
    diffs = [f"{cid}: only in one table" for cid in sorted(set(ta) ^ set(tb))]
    for cid in sorted(set(ta) & set(tb)):
        ra, rb = ta[cid], tb[cid]
        for k in sorted(set(ra) | set(rb)):
            va, vb = ra.get(k), rb.get(k)
            if isinstance(va, int | float) and isinstance(vb, int | float) and not isinstance(va, bool):
                if not (va == vb or abs(va - vb) <= tol * max(1.0, abs(va), abs(vb))
                        or (math.isnan(va) and math.isnan(vb))):
                    diffs.append(f"{cid}: {k} {va!r} != {vb!r}")
            elif va != vb:
                diffs.append(f"{cid}: {k} {va!r} != {vb!r}")
    return diffs


__all__ = ["KEY_COLUMNS", "RUN_COLUMNS", "cluster_interval", "interval", "metric_table", "ratios", "summary_markdown",
           "table_differences", "to_table", "write_plots", "write_report", "write_tables"]
