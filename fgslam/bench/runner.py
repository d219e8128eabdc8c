"""The bench driver: turn a suite into jobs, keep an engine's slots busy, enforce time limits, retry, record.

:func:`run_suite` simulates each missing log once (into the cache, by content hash) and runs the cells of a log as
soon as it is there. Every finished cell is written at once, atomically, to ``DIR/cells/<cell-id>.json`` (its row
of the results table), so an interrupted suite loses only the cells that were running, and ``resume=True`` runs
only the cells with no file. A cell (or a simulation) that raises, runs past ``timeout_s`` or whose worker dies
is retried ``suite.retries`` times (default once); its row then carries the error, and the suite goes on.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgslam import __version__
from fgslam.bench.suite import Cell, LogSpec, Suite
from fgslam.errors import FgslamError, SuiteError

# the driver's poll period: how late a finished job or a time limit is noticed at most
POLL_S = 0.05
# extra time a job may wait for its worker to start (a fresh process, a Ray worker after a kill) before its limit
START_GRACE_S = 120.0
ProgressFn = Callable[[int, int, int], None]  # (done, failed, remaining)


@dataclass
class BenchRun:
    """A finished (or interrupted) suite run: its rows in suite order and how it ran."""

    out: Path
    rows: list[dict[str, Any]]
    engine: str
    slots: int
    ran: int  # cells run now
    reused: int  # cells found in DIR (resume)
    wall_s: float
    jobs: list[dict[str, Any]] = field(default_factory=list)  # per job: kind, exec_s, roundtrip_s, host
    files: list[Path] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return sum(1 for r in self.rows if r.get("error"))

    @property
    def done(self) -> int:
        return len(self.rows) - self.failed

    def overhead_per_cell_s(self) -> float | None:
        """Mean of (driver's submit-to-result time - the worker's own time) over the cells that ran here."""
        vals = [j["roundtrip_s"] - j["exec_s"] for j in self.jobs if j["kind"] == "cell" and j["exec_s"] is not None]
        return sum(vals) / len(vals) if vals else None

    def summary(self) -> dict[str, Any]:
        return {"out": str(self.out), "engine": self.engine, "workers": self.slots, "cells": len(self.rows),
                "done": self.done, "failed": self.failed, "ran": self.ran, "reused": self.reused,
                "wall_s": self.wall_s, "overhead_per_cell_s": self.overhead_per_cell_s(),
                "files": [str(f) for f in self.files]}


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _cell_row(suite: Suite, cell: Cell) -> dict[str, Any]:
    row: dict[str, Any] = {"cell_id": cell.id, "suite": suite.name, "log": cell.log.label, "log_kind": cell.log.kind,
                           "seed": cell.log.seed, "method": cell.method, "overrides": cell.overrides_label,
                           "group": cell.group}
    if suite.set_name:  # a set of a sets file: which one (docs/bench.md, "Tuning and evaluation sets")
        row.update({"set": suite.set_name, "role": suite.role})
    for k, v in cell.overrides:
        row[f"cfg.{k}"] = v
    return row


def read_cells(out: Path, cells: list[Cell]) -> dict[str, dict[str, Any]]:
    """The rows already in ``out/cells`` of these cells (an unreadable file counts as missing)."""
    rows = {}
    for cell in cells:
        p = out / "cells" / f"{cell.id}.json"
        if p.is_file():
            try:
                rows[cell.id] = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
    return rows


def run_suite(suite: Suite, out: str | Path, engine: str = "local", workers: int | None = None,
              address: str | None = None, resume: bool = False, cache_dir: str | Path | None = None,
              progress: ProgressFn | None = None, after_cell: Callable[[dict[str, Any]], None] | None = None,
              report: bool = True) -> BenchRun:
    """Run every cell of ``suite`` missing from ``out`` and write the results (see the module doc).

    ``cache_dir``: where simulated logs are kept (default ``out/logs``); ``after_cell(row)`` is called as each
    cell is recorded (a test's hook); ``report=False`` skips the tables, summary and plots."""
    from fgslam.bench.engines import make_engine

    t_start = time.perf_counter()
    out = Path(out)
    cells = suite.cells()
    ids = [c.id for c in cells]
    if len(set(ids)) != len(ids):
        raise SuiteError(f"{suite.source or suite.name}: two cells are the same (a log or method named twice?)")
    cells_dir = out / "cells"
    if not resume and cells_dir.is_dir() and any(cells_dir.glob("*.json")):
        raise FgslamError(f"{out}: holds the cells of an earlier run; --resume to finish it, or another --out")
    cells_dir.mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    cache = Path(cache_dir) if cache_dir is not None else out / "logs"
    rows = read_cells(out, cells) if resume else {}
    reused = len(rows)
    todo = [c for c in cells if c.id not in rows]

    # the logs: recorded ones are ready; simulated ones are ready when in the cache, else one sim job each
    log_paths: dict[str, str] = {}
    waiting: dict[str, list[Cell]] = {}
    sims: dict[str, dict[str, Any]] = {}
    ready: deque[tuple[Cell, int]] = deque()  # (cell, attempt) whose log is there

    def log_key(spec: LogSpec) -> str:
        return spec.cache_key() if spec.simulated else spec.path

    for cell in todo:
        key = log_key(cell.log)
        if not cell.log.simulated:
            log_paths[key] = cell.log.path
        elif key not in log_paths and key not in sims:
            dest = cache / key
            if (dest / "meta.yaml").is_file():
                log_paths[key] = str(dest.resolve())
            else:
                spec = cell.log
                sims[key] = {"kind": "sim", "id": f"sim-{key}", "dest": str(dest.resolve()),
                             "log": {"kind": spec.kind, "label": spec.label, "path": spec.path, "seed": spec.seed,
                                     "sim": spec.sim}}
        if key in log_paths:
            ready.append((cell, 1))
        else:
            waiting.setdefault(key, []).append(cell)
    pending_sims: deque[tuple[dict[str, Any], int]] = deque((s, 1) for s in sims.values())

    jobs_log: list[dict[str, Any]] = []
    done = sum(1 for r in rows.values() if not r.get("error"))
    failed = len(rows) - done
    engine_name, slots = engine, workers or 0
    if progress is not None:
        progress(done, failed, len(cells) - len(rows))

    def cell_job(cell: Cell) -> dict[str, Any]:
        return {"kind": "cell", "id": cell.id, "method": cell.method, "label": cell.log.label,
                "log_path": log_paths[log_key(cell.log)], "config": suite.cell_config(cell),
                "run_dir": str((out / "runs" / cell.id).resolve())}

    def record(cell: Cell, rep: dict[str, Any], attempt: int, roundtrip_s: float, first_error: str | None) -> None:
        nonlocal done, failed
        row = _cell_row(suite, cell)
        for k, v in (rep.get("result") or {}).items():
            row.setdefault(k, v)  # a metric never overwrites a key column
        exec_s = rep.get("exec_s")
        row.update({"cell_wall_s": exec_s if exec_s is not None else roundtrip_s,
                    "overhead_s": roundtrip_s - exec_s if exec_s is not None else None,
                    "host": rep.get("host"), "pid": rep.get("pid"), "engine": engine_name,
                    "fgslam_version": __version__, "attempts": attempt,
                    "log_path": log_paths.get(log_key(cell.log)), "error": rep.get("error"),
                    "first_error": first_error})
        _write_atomic(cells_dir / f"{cell.id}.json", json.dumps(row, indent=1, default=str) + "\n")
        rows[cell.id] = row
        if row["error"]:
            failed += 1
        else:
            done += 1
        if progress is not None:
            progress(done, failed, len(cells) - len(rows))
        if after_cell is not None:
            after_cell(row)

    eng = make_engine(engine, workers, address) if todo else None
    if eng is not None:
        engine_name, slots = eng.name, eng.slots
    by_id = {c.id: c for c in todo}
    # job id -> (job, attempt, submitted at)
    running: dict[str, tuple[dict[str, Any], int, float]] = {}
    first_errors: dict[str, str] = {}
    try:
        while eng is not None and (ready or pending_sims or running):
            while len(running) < eng.slots and (ready or pending_sims):
                if ready:
                    cell, attempt = ready.popleft()
                    job = cell_job(cell)
                else:
                    job, attempt = pending_sims.popleft()
                eng.submit(job, attempt)
                running[job["id"]] = (job, attempt, time.perf_counter())
            finished = eng.wait(POLL_S)
            now = time.perf_counter()
            for job_id, (_job, _attempt, t0) in list(running.items()):
                # the limit runs from the job's start on its worker; one that has not begun gets START_GRACE_S more
                began = eng.started_at(job_id)
                since = now - began if began is not None else now - t0 - START_GRACE_S
                if since > suite.timeout_s and all(r["id"] != job_id for r in finished):
                    eng.cancel(job_id)
                    finished.append({"id": job_id, "ok": False, "result": None, "host": None, "pid": None,
                                     "exec_s": None,
                                     "error": f"Timeout: ran past the time limit of {suite.timeout_s:g} s"})
            for rep in finished:
                if rep["id"] not in running:
                    continue  # a job cancelled after its time limit that finished anyway
                job, attempt, t0 = running.pop(rep["id"])
                roundtrip_s = time.perf_counter() - t0
                jobs_log.append({"id": job["id"], "kind": job["kind"], "attempt": attempt, "ok": rep["ok"],
                                 "exec_s": rep.get("exec_s"), "roundtrip_s": roundtrip_s, "host": rep.get("host")})
                if not rep["ok"] and attempt <= suite.retries:
                    first_errors.setdefault(job["id"], rep["error"])
                    if job["kind"] == "sim":
                        pending_sims.appendleft((job, attempt + 1))
                    else:
                        ready.appendleft((by_id[job["id"]], attempt + 1))
                    continue
                if job["kind"] == "sim":
                    key = job["id"].removeprefix("sim-")
                    blocked = waiting.pop(key, [])
                    if rep["ok"]:
                        log_paths[key] = rep["result"]["path"]
                        # its cells next: the log is fresh in the page cache
                        ready.extendleft((c, 1) for c in reversed(blocked))
                    else:
                        for cell in blocked:
                            record(cell, {"error": f"simulate {cell.log.label} (seed {cell.log.seed}): "
                                                   f"{rep['error']}"}, attempt, 0.0,
                                   first_errors.get(job["id"]))
                else:
                    record(by_id[job["id"]], rep, attempt, roundtrip_s, first_errors.get(job["id"]))
    finally:
        if eng is not None:
            eng.close()
        run = BenchRun(out, [rows[i] for i in ids if i in rows], engine_name, slots, len(rows) - reused, reused,
                       time.perf_counter() - t_start, jobs_log)
        meta = {**run.summary(), "suite": suite.name, "suite_file": suite.source, "set": suite.set_name or None,
                "role": suite.role or None, "host": socket.gethostname(),
                "fgslam_version": __version__, "complete": len(rows) == len(cells), "jobs": jobs_log}
        _write_atomic(out / "bench.json", json.dumps(meta, indent=1, default=str) + "\n")
        if report and rows:
            from fgslam.bench.report import write_report

            run.files = write_report(run.rows, suite, out)
    return run


__all__ = ["BenchRun", "read_cells", "run_suite"]
