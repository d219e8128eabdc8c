"""The ``fgslam`` command line (typer). Heavy imports happen inside the commands.

Conventions of every command: known errors (:class:`~fgslam.errors.FgslamError`) and a bad choice value print one
line on stderr and exit with code 1; ``--json`` prints one JSON document on stdout and nothing else there
(progress, logs and warnings go to stderr); ``--quiet`` prints nothing but errors (and the ``--json`` document
when both are given); progress bars (:mod:`fgslam.progress`) are drawn on stderr, only on a terminal.
"""

from __future__ import annotations

import functools
import logging
import re
import sys
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from typer.core import TyperGroup

from fgslam import __version__
from fgslam.commands.common import JSON_HELP, QUIET_HELP, echo_json
from fgslam.errors import FgslamError

F = TypeVar("F", bound=Callable[..., Any])


def _choice_error(exc: typer.BadParameter) -> str | None:
    """The one-line message of a bad value for an enum option (``None``: not a choice option)."""
    param = exc.param
    if param is None:
        return None
    desc = getattr(param, "type_descriptor", None)
    choices = getattr(desc, "choices", None) if desc is not None else None
    if not choices:
        return None
    allowed = [str(getattr(c, "value", c)) for c in choices]
    kind = type(choices[0])
    # the enum's __what__ ("export format"), else its class name in words (RerunMode: "rerun mode")
    what = getattr(kind, "__what__", None) or re.sub(r"(?<!^)(?=[A-Z])", " ", kind.__name__).lower()
    # typer validates with pydantic: the rejected input is in the cause (a list option: the whole list)
    bad: Any = None
    cause = exc.__cause__
    errors = getattr(cause, "errors", None)
    if callable(errors):
        try:
            bad = errors()[0].get("input")
        except (IndexError, TypeError, AttributeError):
            bad = None
    if isinstance(bad, list | tuple):
        bad = next((b for b in bad if str(getattr(b, "value", b)) not in allowed), None)
    opts = list(getattr(param, "opts", ()) or ())
    opt = next((o for o in opts if o.startswith("--")), opts[0] if opts else what)
    value = f" {str(bad)!r}" if bad is not None else ""
    return f"fgslam: error: {opt}: unknown {what}{value} (known: {', '.join(allowed)})"


def _plain_flag(param: Any) -> Any:
    if param is not None and getattr(param, "is_flag", False) and param.metavar is None:
        param.metavar = ""
    return param


def _plain_flags(cmd: Any) -> None:
    """No ``<bool>`` type label beside flags in --help (they take no value), --help included (made on first use);
    recursively for sub-groups."""
    for param in getattr(cmd, "params", ()):
        _plain_flag(param)
    make_help = cmd.get_help_option
    cmd.get_help_option = lambda ctx: _plain_flag(make_help(ctx))
    for sub in getattr(cmd, "commands", {}).values():
        _plain_flags(sub)


class FgslamGroup(TyperGroup):
    """The root command group: a bad value of a choice option is one line and exit 1, like every bad input."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _plain_flags(self)

    def get_params(self, ctx: Any) -> list[Any]:
        # typer adds --install-completion / --show-completion after __init__
        return [_plain_flag(p) for p in super().get_params(ctx)]

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except typer.BadParameter as exc:
            line = _choice_error(exc)
            if line is None:
                raise
            typer.echo(line, err=True)
            raise typer.Exit(1) from None


app = typer.Typer(
    name="fgslam",
    cls=FgslamGroup,
    help="Factor-graph state estimation for small drones: simulate, replay, compare, export.\n\n"
    "Example: fgslam simulate --scenario translate-y-2m --out runs/ty2 && fgslam info runs/ty2\n\n"
    "Every command: --help for its options and examples; --json and --quiet where it prints results.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
config_app = typer.Typer(help="Show and check configuration files.", no_args_is_help=True)
app.add_typer(config_app, name="config")


def known_errors(fn: F) -> F:
    """Turn known errors into one line on stderr and exit code 1; with ``quiet=True`` (the command's --quiet),
    fgslam's log records below ERROR are not shown while the command runs."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        logger = logging.getLogger("fgslam")
        level = logger.level
        if kwargs.get("quiet"):
            logger.setLevel(logging.ERROR)
        try:
            return fn(*args, **kwargs)
        except FgslamError as exc:
            typer.echo(f"fgslam: error: {exc}", err=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.echo("fgslam: interrupted", err=True)
            raise typer.Exit(130) from None
        finally:
            logger.setLevel(level)

    return wrapper  # type: ignore[return-value]


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"fgslam {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version_callback, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """fgslam: a GTSAM iSAM2 smoother that replaces replace-on-arrival fusion on small drones."""


class CameraChoice(StrEnum):
    __what__ = "camera"
    bottom = "bottom"
    front = "front"


class WorldChoice(StrEnum):
    """fgslam.sim.world.FLOOR_KINDS (tests/test_sim_worlds.py checks that they agree)."""

    __what__ = "world"
    flat = "flat"
    ramp = "ramp"
    steps = "steps"
    uneven = "uneven"
    checkerboard = "checkerboard"


def parse_start(text: str) -> tuple[float, float, float]:
    """``"X,Y,YAW"`` (m, m, degrees) as ``(x_m, y_m, yaw_rad)``; FgslamError naming the problem otherwise."""
    import math

    parts = [p.strip() for p in text.split(",")]
    try:
        x, y, yaw_deg = (float(p) for p in parts)
    except ValueError:
        raise FgslamError(f"--start must be X,Y,YAW (metres, metres, degrees), got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, yaw_deg)):
        raise FgslamError(f"--start must be finite numbers, got {text!r}")
    return x, y, math.radians(yaw_deg)


@app.command()
@known_errors
def simulate(
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output log folder.")] = None,
    scenario: Annotated[str | None, typer.Option("--scenario", "-s", help="Scenario name (see --list).")] = None,
    trajectory: Annotated[
        Path | None, typer.Option("--trajectory", "-t", help="Fly this TUM trajectory (t x y z qx qy qz qw, s).")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of every random draw (world, sensors, noise).")] = 0,
    start: Annotated[str | None, typer.Option(
        "--start", metavar="X,Y,YAW", help="Fly from this pose of the world (m, m, degrees): the ground truth and "
                                           "images are in the world frame, the AHRS yaw relative to take-off "
                                           "(the estimator is not told the start).")] = None,
    world_seed: Annotated[int | None, typer.Option(
        "--world-seed", help="Seed of the world alone (default: from --seed), so that flights with different "
                             "--seed fly over one world.")] = None,
    repeat: Annotated[int, typer.Option("--repeat", min=1, help="Fly the scenario or trajectory this many times back "
                                                                "to back (one that ends where it starts, at rest; "
                                                                "e.g. a long soak flight).")] = 1,
    camera: Annotated[CameraChoice | None, typer.Option("--camera", help="Camera: bottom (default) or front.")] = None,
    distortion: Annotated[
        bool, typer.Option("--distortion", help="Render with the real AR.Drone lens distortion.")
    ] = False,
    imu: Annotated[bool, typer.Option("--imu", help="Also simulate a raw IMU (imu0/).")] = False,
    world: Annotated[WorldChoice | None, typer.Option(
        "--world", help="Floor of the world (config sim.world.floor; default: the scenario's own, flat for most): "
                        "flat (the plane z = 0), ramp (+0.15 m over y 0.4..1.9 m, then a plateau), steps (0.10 m "
                        "risers at y = 0.6 and 1.4 m), uneven (smooth +-0.10 m bumps from the seed), checkerboard "
                        "(flat, repeating 1 m mats of 8 cm squares). The take-off area (0.4 m around the origin) "
                        "stays at z = 0.")] = None,
    config: Annotated[
        Path | None, typer.Option("--config", "-c", help="YAML config (see 'fgslam config dump').")
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing log in --out.")] = False,
    list_: Annotated[bool, typer.Option("--list", help="List the scenarios and exit.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
    augment: Annotated[
        Path | None, typer.Option("--augment", help="Render a camera along this real log's ground truth instead, "
                                                    "keeping its real navdata, IMU, sonar and attitude.")
    ] = None,
    sensors_from: Annotated[
        Path | None, typer.Option("--sensors-from", help="Simulate navdata, sonar and attitude along this real "
                                                         "log's ground truth instead, keeping its real camera.")
    ] = None,
    exposure_ms: Annotated[float | None, typer.Option(
        "--exposure-ms", metavar="MS", help="Motion blur: integrate each frame over an exposure of MS around its "
                                            "stamp along the true motion (sim.render.exposure_ms; 0: sharp).")] = None,
    rolling_shutter_ms: Annotated[float | None, typer.Option(
        "--rolling-shutter-ms", metavar="MS", help="Rolling shutter: read the rows out top to bottom over MS, the "
                                                   "stamp being the first row's (sim.render.rolling_shutter_ms; "
                                                   "0: global shutter).")] = None,
    auto_exposure: Annotated[bool, typer.Option(
        "--auto-exposure", help="Auto-exposure steps: the gain jumps 20-40 % at seeded random times and settles back "
                                "in ~0.3-1 s (sim.render.auto_exposure).")] = False,
    noise_profile: Annotated[str | None, typer.Option(
        "--noise-profile", metavar="NAME", help="Sensor noise: default (the estimator's model), tud (the TU Delft "
                                                "flight's measured errors) or harsh (twice default, with bias jumps; "
                                                "sim.noise_profile).")] = None,
    time_jitter_ms: Annotated[float | None, typer.Option(
        "--time-jitter-ms", metavar="MS", help="Gaussian jitter of std MS on the navdata and camera stamps "
                                               "written (sim.time_jitter_ms; 0: exact).")] = None,
) -> None:
    """Fly a simulated drone over a textured world and write a log with ground truth.

    It flies a scenario (--scenario, see --list) or any TUM trajectory (--trajectory) over the simulated floor;
    --augment renders a camera along a real log's ground truth instead, keeping its real sensors;
    --sensors-from does the reverse: it keeps a real log's camera and ground truth and simulates navdata, sonar and
    attitude along that ground truth (--noise-profile, --seed; a flat floor at z = 0).

    --world replaces the floor (flat, ramp, steps, uneven, checkerboard) of any scenario or trajectory: the non-flat
    ones break the estimator's floor-at-z-0 model (the simulated sonar sees the true floor height), checkerboard
    its descriptor matching. The ramp-, steps-, uneven- and checkerboard- scenarios come with theirs.
    Effects the estimator does not model (each a sim config key, off by default): --exposure-ms (motion blur,
    exposure centred on the stamp), --rolling-shutter-ms (stamp = first row), --auto-exposure, --noise-profile and
    --time-jitter-ms; with --augment only the camera effects apply (its sensors are real).

    Examples:

      fgslam simulate --list

      fgslam simulate --scenario translate-y-2m --out runs/ty2 --seed 1

      fgslam simulate --scenario cluttered-y-2m --camera front --distortion --out runs/front

      fgslam simulate --trajectory my_flight.tum --out runs/mine

      fgslam simulate --scenario translate-x-2m --start 1.2,0.3,20 --seed 2 --world-seed 0 --out runs/f2

      fgslam simulate --scenario back-and-forth-y-2m --repeat 40 --out runs/bf-10min

      fgslam simulate --scenario square-loop-4m --world uneven --out runs/sq-uneven

      fgslam simulate --augment runs/tud --out runs/tud-cam

      fgslam simulate --sensors-from runs/cityu --out runs/cityu-sim --seed 0 --noise-profile tud

      fgslam simulate --scenario square-loop-4m --exposure-ms 8 --rolling-shutter-ms 10.8 --out runs/sq-blur-rs

      fgslam simulate --scenario back-and-forth-y-2m --noise-profile harsh --time-jitter-ms 2 --out runs/bf-harsh
    """
    from fgslam.sim.scenarios import SCENARIOS, get_scenario, scenario_from_trajectory_file

    if list_:
        if as_json:
            echo_json({name: {"duration_s": sc.duration_s, "description": sc.description}
                       for name, sc in SCENARIOS.items()})
            return
        width = max(len(n) for n in SCENARIOS)
        for name, sc in SCENARIOS.items():
            typer.echo(f"{name:<{width}}  {sc.duration_s:5.1f} s  {sc.description}")
        return
    if out is None:
        raise FgslamError("--out is required (the folder to write the log to)")
    render_flags: dict[str, Any] = {}
    if exposure_ms is not None:
        render_flags["exposure_ms"] = exposure_ms
    if rolling_shutter_ms is not None:
        render_flags["rolling_shutter_ms"] = rolling_shutter_ms
    if auto_exposure:
        render_flags["auto_exposure"] = True
    flags: dict[str, Any] = {"render": render_flags} if render_flags else {}
    if noise_profile is not None:
        flags["noise_profile"] = noise_profile
    if time_jitter_ms is not None:
        flags["time_jitter_ms"] = time_jitter_ms
    if (start is not None or world_seed is not None) and (augment is not None or sensors_from is not None):
        raise FgslamError("--start and --world-seed apply to --scenario or --trajectory flights only")
    if sensors_from is not None:
        if augment is not None or scenario is not None or trajectory is not None:
            raise FgslamError("--sensors-from simulates sensors along a real log: not with --augment, --scenario "
                              "or --trajectory")
        unused = {"--repeat": repeat != 1, "--camera": camera is not None, "--distortion": distortion,
                  "--imu": imu, "--world": world is not None, "--time-jitter-ms": time_jitter_ms is not None,
                  "--exposure-ms/--rolling-shutter-ms/--auto-exposure": bool(render_flags)}
        for opt, given in unused.items():
            if given:
                raise FgslamError(f"{opt} does not apply to --sensors-from (it keeps the real camera; navdata, "
                                  "sonar and attitude only)")
        from fgslam.sim.sensors_from import sensors_from_command

        sensors_from_command(sensors_from, out, seed=seed, config_path=config, profile=noise_profile,
                             overwrite=overwrite, quiet=quiet)
        return
    if augment is not None:
        if repeat != 1:
            raise FgslamError("--repeat flies a --scenario or --trajectory again, not an --augment log")
        for opt, value in (("--noise-profile", noise_profile), ("--time-jitter-ms", time_jitter_ms)):
            if value is not None:
                raise FgslamError(f"{opt} changes simulated sensors; --augment keeps the recording's real ones")
        from fgslam.sim.augment import augment_command

        augment_command(augment, out, seed=seed, config_path=config, camera=camera.value if camera else None,
                        distortion=distortion, overwrite=overwrite, quiet=quiet,
                        flags={**flags, "world": {"floor": world.value}} if world else flags)
        return
    if (scenario is None) == (trajectory is None):
        raise FgslamError("give exactly one of --scenario NAME or --trajectory FILE")
    sc = get_scenario(scenario) if scenario is not None else scenario_from_trajectory_file(trajectory)  # type: ignore[arg-type]
    sc = sc.repeated(repeat)

    from fgslam.config import SimConfig, merge, user_section
    from fgslam.progress import progress_bar
    from fgslam.sim.simulate import resolve_sim_config
    from fgslam.sim.simulate import simulate as run_simulation

    user = user_section(config, "sim")
    cfg = resolve_sim_config(sc, SimConfig(), user, camera.value if camera else None, flags)
    if distortion:
        cfg = merge(cfg, {"camera": {"distortion": True}}, "sim")
    if imu:
        cfg = merge(cfg, {"sensors": {"imu_enabled": True}}, "sim")
    if world is not None:
        cfg = merge(cfg, {"world": {"floor": world.value}}, "sim")

    start_pose = parse_start(start) if start is not None else None
    with progress_bar("simulate", sc.name, quiet) as progress:
        res = run_simulation(sc, out, seed=seed, config=cfg, progress=progress, overwrite=overwrite,
                             start=start_pose, world_seed=world_seed)
    from fgslam.config import Config, dump_config

    dump_config(Config(sim=cfg), Path(out) / "config.yaml")
    if as_json:
        echo_json({"path": str(res.path), "scenario": sc.name, "seed": seed, "duration_s": res.duration_s,
                   "frames": res.frames, "counts": res.counts, "wall_s": res.wall_s,
                   "render_ms_mean": res.render_ms_mean})
    elif not quiet:
        counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
        typer.echo(f"wrote {res.path} ({sc.name}, seed {seed}, {res.duration_s:.1f} s): {counts}; "
                   f"{res.wall_s:.2f} s wall, {res.render_ms_mean:.1f} ms/frame render")


@app.command()
@known_errors
def info(
    log: Annotated[Path, typer.Argument(help="A log folder.")],
    as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
    lenient: Annotated[bool, typer.Option("--lenient", help="Skip bad rows/images instead of failing.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
) -> None:
    """Print what a log holds: streams, counts, rates, time spans, ground-truth path length.

    Example: fgslam info runs/ty2 --json
    """
    from fgslam.io.logformat import LogReader

    reader = LogReader(log, strict=not lenient)
    summary = reader.summary()
    if as_json:
        echo_json(summary)
        return
    if quiet:
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(f"[bold]{summary['path']}[/]  scenario: {summary['scenario'] or '-'}  source: {summary['source']}")
    table = Table()
    for col in ("stream", "count", "duration s", "rate Hz", "declared Hz"):
        table.add_column(col, justify="right" if col != "stream" else "left")
    for name, s in summary["streams"].items():
        rate = f"{s['rate_hz']:.2f}" if s["rate_hz"] else "-"
        decl = f"{s['declared_rate_hz']:.2f}" if s["declared_rate_hz"] else "-"
        table.add_row(name, str(s["count"]), f"{s['duration_s']:.3f}", rate, decl)
    console.print(table)
    if "camera" in summary:
        c = summary["camera"]
        console.print(f"camera: {c['width']}x{c['height']} fx={c['fx']:.1f} fy={c['fy']:.1f} "
                      f"cx={c['cx']:.1f} cy={c['cy']:.1f} distortion={c['distortion']}")
    if "groundtruth_path_length_m" in summary:
        console.print(f"ground-truth path length: {summary['groundtruth_path_length_m']:.3f} m")
    for p in summary["problems"]:
        typer.echo(f"skipped: {p}", err=True)


@config_app.command("dump")
@known_errors
def config_dump(
    config: Annotated[Path | None, typer.Argument(help="A YAML file to resolve over the defaults.")] = None,
    section: Annotated[str | None, typer.Option("--section", help="Only this section (e.g. sim, sim.sensors).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print it as JSON instead of YAML.")] = False,
) -> None:
    """Print the configuration (the defaults, or a file resolved over them) as YAML.

    Example: fgslam config dump > my.yaml; edit it; fgslam simulate --config my.yaml ...
    """
    from fgslam.config import dump_config, load_config

    cfg: Any = load_config(config)
    if section:
        for part in section.split("."):
            if not hasattr(cfg, part):
                raise FgslamError(f"unknown config section {section!r}")
            cfg = getattr(cfg, part)
    if as_json:
        from fgslam.config import to_dict

        echo_json(to_dict(cfg))
        return
    sys.stdout.write(dump_config(cfg))


@config_app.command("check")
@known_errors
def config_check(
    config: Annotated[Path, typer.Argument(help="A YAML config file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print {\"config\", \"ok\", \"error\"} as JSON.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but the error; the exit code "
                                                              "says whether the file is valid.")] = False,
) -> None:
    """Validate a config file; prints 'ok' or the bad key and exits 1.

    Example: fgslam config check my.yaml
    """
    from fgslam.config import load_config

    try:
        load_config(config)
    except FgslamError as exc:
        if as_json:
            echo_json({"config": str(config), "ok": False, "error": str(exc)})
        raise
    if as_json:
        echo_json({"config": str(config), "ok": True, "error": None})
    elif not quiet:
        typer.echo(f"{config}: ok")


def _register_command_modules() -> None:
    import importlib

    from fgslam.commands import COMMAND_MODULES

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(app)


_register_command_modules()


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
