"""CLI commands of the ardrone part (registered by fgslam.cli): ``inspect navdata|pave``, ``fake-drone``, ``record``.

Only typer and the standard library are imported here; the drivers load inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from fgslam.cli import known_errors
from fgslam.commands import driver_options as dopt
from fgslam.commands import fault_options as fopt
from fgslam.commands.choices import PaveHeader
from fgslam.commands.common import QUIET_HELP, echo_json
from fgslam.commands.driver_options import parse_driver_options  # noqa: F401  (the undeclared options)


def record_driver(driver_name: str, options: dict[str, Any], out: Path, duration_s: float | None = None,
                  overwrite: bool = False, max_idle_s: float = 10.0) -> dict[str, Any]:
    """Open driver ``driver_name`` with ``options``, write every measurement to the log ``out``; a summary dict.

    The driver's stream is read in a worker thread so that ``duration_s`` (or Ctrl-C) ends the recording even
    when no data arrives; a recording also ends after ``max_idle_s`` without any measurement.
    """
    import queue
    import threading
    import time

    from fgslam import __version__
    from fgslam.drivers import open_driver
    from fgslam.geometry import T_BODY_CAM_BOTTOM
    from fgslam.io.logformat import LogMeta, LogWriter
    from fgslam.types import ARDRONE_BOTTOM_CALIB, CameraIntrinsics, Measurement, Sensor

    drv = open_driver(driver_name, **options)
    meta = LogMeta(source=f"fgslam record {__version__} --driver {driver_name}", streams=(),
                   extra={"driver": driver_name, "driver_options": {k: str(v) for k, v in options.items()}})
    writer: LogWriter | None = None
    items: queue.Queue[Measurement | BaseException | None] = queue.Queue(10000)
    counts: dict[str, int] = {}
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    skipped = 0
    frame_shape: tuple[int, ...] | None = None

    def pump() -> None:
        try:
            for m in drv.stream():
                items.put(m)
        except BaseException as exc:  # handed to the main thread, which raises it
            items.put(exc)
        items.put(None)

    t_start = time.monotonic()
    try:
        drv.open()
        writer = LogWriter(out, meta, overwrite=overwrite)
        worker = threading.Thread(target=pump, name="record-pump", daemon=True)
        worker.start()
        last_item = time.monotonic()
        stopping = False
        while True:
            if not stopping and duration_s is not None and time.monotonic() - t_start >= duration_s:
                # stop receiving, then write what was already received (the stream flushes and ends)
                stopping = True
                drv.close()
                last_item = time.monotonic()
            try:
                m = items.get(timeout=0.1)
            except queue.Empty:
                if time.monotonic() - last_item > (2.0 if stopping else max_idle_s):
                    break
                continue
            if m is None:
                break
            if isinstance(m, BaseException):
                raise m
            last_item = time.monotonic()
            key = m.sensor.value
            if key in last and m.t_ns <= last[key]:
                skipped += 1
                continue
            if m.sensor is Sensor.CAMERA and frame_shape is None:
                frame_shape = m.data.image.shape  # type: ignore[union-attr]
            writer.write(m)
            counts[key] = counts.get(key, 0) + 1
            first.setdefault(key, m.t_ns)
            last[key] = m.t_ns
    finally:
        drv.close()
        rates = {k: (counts[k] - 1) * 1e9 / (last[k] - first[k]) for k in counts if last[k] > first[k]}
        meta.rates_hz = rates
        if writer is not None and frame_shape is not None:
            h, w = frame_shape[:2]
            base = ARDRONE_BOTTOM_CALIB
            sx, sy = w / base.width, h / base.height
            meta.camera = CameraIntrinsics(w, h, base.fx * sx, base.fy * sy, base.cx * sx, base.cy * sy,
                                           base.distortion, rates.get(Sensor.CAMERA.value, 30.0))
            meta.T_body_cam = T_BODY_CAM_BOTTOM.copy()
            meta.extra["camera_note"] = "intrinsics assumed: ardrone_autonomy bottom calibration scaled to the frames"
        meta.extra["recorded_s"] = time.monotonic() - t_start
        if writer is not None:
            writer.close()
    if writer is None:
        return {}
    summary: dict[str, Any] = {"out": str(out), "driver": driver_name, "counts": counts,
                               "rates_hz": {k: round(v, 3) for k, v in rates.items()},
                               "skipped_non_increasing": skipped}
    from fgslam.drivers.ardrone.driver import ArdroneDriver

    if isinstance(drv, ArdroneDriver):
        summary["driver_stats"] = drv.stats.to_json()
    return summary


JSON_ONLY_HELP = "Print the result as JSON on stdout (the default and only form)."


def register(app: typer.Typer) -> None:
    """Add this part's commands to the fgslam app."""
    inspect_app = typer.Typer(help="Decode raw AR.Drone captures (navdata datagrams, PaVE video).",
                              no_args_is_help=True)
    app.add_typer(inspect_app, name="inspect")

    @inspect_app.command("navdata")
    @known_errors
    def inspect_navdata(
        file: Annotated[Path, typer.Argument(help="A file holding one navdata UDP datagram.")],
        no_verify: Annotated[bool, typer.Option("--no-verify", help="Do not check the checksum.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_ONLY_HELP, show_default=False)] = True,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors; the exit code says "
                                                                  "whether the datagram decodes.")] = False,
    ) -> None:
        """Print a navdata datagram as JSON: header, state bits, sequence, every option, checksum, SI/FLU values.

        Example: fgslam inspect navdata ../shared/datasets/ardrone_navdata_packets/navdata.bin
        """
        from fgslam.drivers.ardrone.navdata import decode_navdata
        from fgslam.errors import DriverError

        try:
            data = file.read_bytes()
        except OSError as exc:
            raise DriverError(f"{file}: {exc.strerror}") from exc
        decoded = decode_navdata(data, verify_checksum=not no_verify).to_json()
        if as_json and not quiet:
            echo_json(decoded)

    @inspect_app.command("pave")
    @known_errors
    def inspect_pave(
        file: Annotated[Path, typer.Argument(help="A raw capture of the TCP 5555 video stream.")],
        frames_out: Annotated[Path | None, typer.Option("--frames-out", help="Write decoded frames as PNG here.")
                              ] = None,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_ONLY_HELP, show_default=False)] = True,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    ) -> None:
        """List the PaVE frames of a capture (number, type, size, timestamp) as JSON and decode the H.264.

        Example: fgslam inspect pave pave.bin --frames-out /tmp/frames
        """
        import cv2

        from fgslam.drivers.ardrone.pave import H264Decoder, iter_pave_frames
        from fgslam.errors import DriverError

        try:
            data = file.read_bytes()
        except OSError as exc:
            raise DriverError(f"{file}: {exc.strerror}") from exc
        decoder = H264Decoder()
        rows: list[dict[str, Any]] = []
        written: list[str] = []
        if frames_out is not None:
            frames_out.mkdir(parents=True, exist_ok=True)
        for frame in iter_pave_frames(data):
            pics = decoder.decode(frame.payload)
            row = frame.info()
            row["decoded"] = bool(pics)
            if pics and frames_out is not None:
                path = frames_out / f"frame_{frame.frame_number:08d}.png"
                cv2.imwrite(str(path), pics[-1])
                written.append(str(path))
            if pics:
                row["picture"] = list(pics[-1].shape)
            rows.append(row)
        if as_json and not quiet:
            echo_json({"file": str(file), "frames": len(rows), "decoded": sum(r["decoded"] for r in rows),
                       "undecodable_before_first_idr": decoder.undecodable, "written": written, "frame_list": rows})

    @app.command("fake-drone")
    @known_errors
    def fake_drone(
        scenario: Annotated[str | None, typer.Option("--scenario", "-s", help="Simulated scenario to fly (see "
                                                     "fgslam simulate --list).")] = None,
        log: Annotated[Path | None, typer.Option("--log", help="Serve an fgslam log instead.")] = None,
        host: Annotated[str, typer.Option("--host", help="Address to serve on.")] = "127.0.0.1",
        port_base: Annotated[int, typer.Option("--port-base", help="Navdata port; video +1, AT +2.")] = 5554,
        duration: Annotated[float | None, typer.Option("--duration", help="Serve this long (s); default: "
                                                       "the flight plus 1 s after the first client.")] = None,
        seed: Annotated[int, typer.Option("--seed", help="Simulation seed.")] = 0,
        pave_header: Annotated[PaveHeader, typer.Option("--pave-header", help="PaVE header size (bytes).")
                               ] = PaveHeader.h64,
        wait_takeoff: Annotated[bool, typer.Option("--wait-takeoff", help="Start landed; fly after AT*REF "
                                                   "take-off.")] = False,
        report: Annotated[Path | None, typer.Option("--report", help="Write what it served/received (JSON).")
                          ] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No status lines (errors only).")] = False,
        loss: fopt.Loss = 0.0,
        reorder: fopt.Reorder = 0.0,
        duplicate: fopt.Duplicate = 0.0,
        delay_ms: fopt.DelayMs = 0.0,
        jitter_ms: fopt.JitterMs = 0.0,
        clock_jump_s: fopt.ClockJumpS = 0.0,
        clock_jump_at_s: fopt.ClockJumpAtS = 3.0,
        fault_seed: fopt.FaultSeed = 0,
        dynamics: Annotated[bool, typer.Option(
            "--dynamics", help="Fly the PCMDs received (a first-order model of the AR.Drone's own attitude and "
                               "vertical-speed loops, fgslam/sim/dynamics.py) instead of a scripted flight; starts "
                               "landed; --scenario then only picks the world.")] = False,
        truth_out: Annotated[Path | None, typer.Option(
            "--truth-out", help="With --dynamics: write the true path here (TUM, origin at take-off, host wall "
                                "clock), appended as it flies.")] = None,
    ) -> None:
        """Serve a simulated AR.Drone 2.0 on the drone's ports (navdata, PaVE/H.264 video, AT commands).

        It flies a scenario (simulated as it goes) or serves a log; point fgslam run or record --driver ardrone
        at it with --host and --port-base. The fault options act on the navdata it sends and the AT commands it
        receives (the TCP video gets the delay and jitter only). Its last line on stdout, also after Ctrl-C or
        SIGTERM, is one JSON object: "state" (landed, flying or emergency), "injected" counts, commands.

        Examples:

          fgslam fake-drone --scenario back-and-forth-y-2m --report fake.json

          fgslam fake-drone --log runs/ty2 --port-base 47554 --duration 20

          fgslam fake-drone --scenario translate-y-2m --wait-takeoff --loss 0.3 --port-base 47554

          fgslam fake-drone --dynamics --seed 1 --truth-out runs/truth.tum --port-base 47554
        """
        import time

        from fgslam.drivers.ardrone.fake import FakeDrone, FakeDroneConfig, flight_from_log, flight_from_scenario
        from fgslam.errors import FgslamError

        flight: Any
        if dynamics:
            from fgslam.drivers.ardrone.dynamic import DynamicFlight

            if log is not None:
                raise FgslamError("--dynamics flies the commands it gets: it serves no --log")
            flight = DynamicFlight(seed=seed, scenario=scenario or "translate-x-2m", truth_out=truth_out)
        elif truth_out is not None:
            raise FgslamError("--truth-out needs --dynamics (a scripted flight's truth is its scenario)")
        elif (scenario is None) == (log is None):
            raise FgslamError("give exactly one of --scenario NAME or --log LOG")
        else:
            flight = flight_from_scenario(scenario, seed) if scenario is not None else flight_from_log(log)  # type: ignore[arg-type]
        faults = fopt.fault_config(loss, reorder, duplicate, delay_ms, jitter_ms, clock_jump_s, clock_jump_at_s,
                                   fault_seed)
        cfg = FakeDroneConfig.with_port_base(port_base, host=host, pave_header_size=int(pave_header.value),
                                             airborne=not (wait_takeoff or dynamics), duration_s=duration,
                                             faults=faults, transition_s=2.5 if dynamics else 1.0)
        fake = FakeDrone(flight, cfg)

        def say(line: str) -> None:
            if not quiet:
                typer.echo(line, err=True)

        signals: list[str] = []
        try:
            with fake, fopt.stop_on_signals(fake.signal_stop) as signals:
                span = "until stopped" if dynamics else f"{flight.duration_s:.1f} s"
                say(f"fake-drone: serving {flight.name} ({span}) on {host} navdata "
                    f"{cfg.navdata_port}, video {cfg.video_port}, AT {cfg.at_port}")
                if duration is not None:
                    fake.wait(duration)
                else:
                    while fake.state.client is None and not fake.wait_stopped(0.1):
                        pass
                    fake.wait(None)
                time.sleep(0.05)
        finally:
            rep = fake.report()
            fopt.echo_last_line({**rep["summary"], "signal": signals[0] if signals else None})
            if report is not None:
                report.write_text(json.dumps(rep))
            s, r = rep["served"], rep["received"]
            say(f"fake-drone: served {s['navdata_packets']} navdata packets ({s['navdata_rate_hz']:.1f} Hz) "
                f"+ {s['demo_packets']} demo, {s['frames']} frames ({s['video_rate_hz']:.1f} Hz); received "
                f"{r['at_commands']} AT commands {r['by_name']}")

    @app.command("record", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    @known_errors
    def record(
        ctx: typer.Context,
        driver: dopt.Driver,
        out: Annotated[Path, typer.Option("--out", "-o", help="Log folder to write.")],
        duration: Annotated[float | None, typer.Option("--duration", help="Stop after this many seconds (default: "
                                                       "at the end of the stream, or Ctrl-C).")] = None,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing log.")] = False,
        max_idle: Annotated[float, typer.Option("--max-idle", help="Stop after this many seconds without data.")
                            ] = 10.0,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No summary (errors only).")] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON on stdout (the default).",
                                              show_default=False)] = True,
        # the drivers' options, one help panel each (as fgslam run)
        host: dopt.Host = dopt.ARDRONE_DEFAULTS["host"],
        port_base: dopt.PortBase = None,
        navdata_port: dopt.NavdataPort = dopt.ARDRONE_DEFAULTS["navdata_port"],
        video_port: dopt.VideoPort = dopt.ARDRONE_DEFAULTS["video_port"],
        at_port: dopt.AtPort = dopt.ARDRONE_DEFAULTS["at_port"],
        video: dopt.Video = dopt.ARDRONE_DEFAULTS["video"],
        video_color: dopt.VideoColor = dopt.ARDRONE_DEFAULTS["video_color"],
        navdata_demo: dopt.NavdataDemo = dopt.ARDRONE_DEFAULTS["navdata_demo"],
        video_channel: dopt.Channel = None,
        connect_timeout_s: dopt.ConnectTimeout = dopt.ARDRONE_DEFAULTS["connect_timeout_s"],
        navdata_timeout_s: dopt.NavdataTimeout = dopt.ARDRONE_DEFAULTS["navdata_timeout_s"],
        connection: dopt.Connection = dopt.MAVLINK_DEFAULTS["connection"],
        baud: dopt.Baud = dopt.MAVLINK_DEFAULTS["baud"],
        source_system: dopt.SourceSystem = dopt.MAVLINK_DEFAULTS["source_system"],
        source_component: dopt.SourceComponent = dopt.MAVLINK_DEFAULTS["source_component"],
        pose_message: dopt.PoseMsg = dopt.MAVLINK_DEFAULTS["pose_message"],
        frame: dopt.Frame = dopt.MAVLINK_DEFAULTS["frame"],
        heartbeat_timeout_s: dopt.HeartbeatTimeout = dopt.MAVLINK_DEFAULTS["heartbeat_timeout_s"],
        idle_timeout_s: dopt.IdleTimeout = dopt.MAVLINK_DEFAULTS["idle_timeout_s"],
        path: dopt.RecordingPath = None,
        lenient: dopt.Lenient = False,
    ) -> None:
        """Record every measurement of a live (or fake) vehicle into an fgslam log; print a summary (JSON).

        The driver's options are below, one panel per driver; any other --name value goes to the driver as a
        keyword (--reorder-s 0.2 -> reorder_s=0.2).

        Examples:

          fgslam record --driver ardrone --host 192.168.1.1 --duration 60 --out runs/flight1

          fgslam record --driver ardrone --host 127.0.0.1 --port-base 47554 --duration 10 --out runs/fake

          fgslam record --driver mavlink --connection udpin:0.0.0.0:14550 --out runs/px4
        """
        options = dopt.driver_kwargs(ctx, driver.value, list(ctx.args))
        summary = record_driver(driver.value, options, out, duration_s=duration, overwrite=overwrite,
                                max_idle_s=max_idle)
        if as_json and not quiet:
            echo_json(summary)
