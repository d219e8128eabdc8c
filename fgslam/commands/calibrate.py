"""CLI command of camera calibration (registered by fgslam.cli): ``fgslam calibrate``."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from fgslam.commands.common import JSON_HELP, QUIET_HELP, echo_json


class ModelChoice(StrEnum):
    __what__ = "lens model"
    radtan = "radtan"
    fisheye = "fisheye"


def register(app: typer.Typer) -> None:
    """Add this part's commands to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def calibrate(
        source: Annotated[str, typer.Argument(help="A folder of images, a glob ('imgs/test*.png'), a video file or "
                                                   "an fgslam log folder.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (camera_info.yaml, report.json, "
                                                              "undistorted.png).")],
        board: Annotated[str, typer.Option("--board", metavar="COLSxROWS",
                                           help="Inner corners of the checkerboard, e.g. 9x6.")] = "9x6",
        square_m: Annotated[float, typer.Option("--square-m", help="Side of a square (m); it scales the board "
                                                                   "poses only, not the intrinsics.")] = 1.0,
        model: Annotated[ModelChoice, typer.Option(
            "--model", help="radtan (OpenCV plumb_bob k1 k2 p1 p2 k3) or fisheye (equidistant k1..k4).")
        ] = ModelChoice.radtan,
        every: Annotated[int, typer.Option("--every", metavar="N", help="Search every N-th frame only.")] = 1,
        max_frames: Annotated[int, typer.Option("--max-frames", metavar="N", help="Calibrate from at most N views, "
                                                "chosen spread over the image and in tilt.")] = 40,
        min_views: Annotated[int, typer.Option("--min-views", metavar="N",
                                               help="Fail with fewer good views than N.")] = 5,
        larger: Annotated[bool, typer.Option(
            "--larger", help="Accept a board larger than --board (a checkerboard floor: the largest regular grid "
                             "found is used).")] = False,
        camera_name: Annotated[str, typer.Option("--camera-name", help="camera_name in the YAML.")] = "camera",
        poses: Annotated[str | None, typer.Option(
            "--poses", metavar="GROUNDTRUTH",
            help="Self-calibrate at known poses instead of from a board: a CityU folder (mocap_data.mat) or a TUM "
                 "file of the body; floor points are tracked (KLT) and bundle-adjusted with the calibration.")] = None,
        plane_z: Annotated[float, typer.Option("--plane-z", metavar="M", help="--poses: the floor's height in the "
                                               "poses' frame (m), the start of its fit (or held with --fix-plane).")
                           ] = 0.0,
        fix_plane: Annotated[bool, typer.Option("--fix-plane", help="--poses: hold the floor at --plane-z.")] = False,
        time_offset_s: Annotated[float, typer.Option(
            "--time-offset-s", help="--poses: sample the pose at image time + this (s; negative for a camera "
                                    "whose images are stamped late).")] = 0.0,
        stamps: Annotated[Path | None, typer.Option("--stamps", help="--poses TUM: 't image_name' lines (else the "
                                                                      "image names are their stamps).")] = None,
        min_track: Annotated[int, typer.Option("--min-track", help="--poses: tracks of fewer kept frames are "
                                               "dropped.")] = 5,
        max_tracks: Annotated[int, typer.Option("--max-tracks", help="--poses: solve with at most N tracks.")] = 3000,
        focal_px: Annotated[float | None, typer.Option("--focal-px", help="--poses: the initial focal (px).")] = None,
        fit_mounting: Annotated[bool, typer.Option(
            "--fit-mounting", help="--poses: also solve for the camera's mounting in the body (a rotation and a "
                                   "lever arm that the poses' camera-body transform lacks; report.json 'mounting'). "
                                   "Its height trades with the plane's on level views: use --fix-plane where the "
                                   "floor's height in the poses' frame is known.")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
    ) -> None:
        """Calibrate a camera from checkerboard views: intrinsics and lens distortion as a ROS camera_info.

        Writes OUT/camera_info.yaml (read by fgslam's camera reader), OUT/report.json (RMS overall and per view,
        views used and rejected, image coverage, parameters and their standard deviations) and OUT/undistorted.png.

        Examples:

          fgslam calibrate calib_images/ --board 9x6 --square-m 0.025 --out calib

          fgslam calibrate calib.mp4 --board 8x6 --model fisheye --every 5 --max-frames 30 --out calib

          fgslam calibrate 'images/test*.png' --board 4x3 --larger --out cityu-calib

          fgslam calibrate cityu_downward_mocap --poses cityu_downward_mocap --every 3 --time-offset-s -0.084 \\
              --out cityu-selfcal

          fgslam calibrate cityu_downward_mocap --poses cityu_downward_mocap --every 3 --fit-mounting --fix-plane \\
              --out cityu-selfcal-mount
        """
        from fgslam.frontend.calibrate import parse_board, run_calibration
        from fgslam.progress import progress_counter

        if poses is not None:
            from fgslam.frontend.selfcal import run_selfcal

            with progress_counter("calibrate", Path(source).name or source, quiet, unit="frames") as progress:
                rep = run_selfcal(source, poses, out, model=model.value, every=every, min_track=min_track,
                                  max_tracks=max_tracks, time_offset_s=time_offset_s, plane_z_m=plane_z,
                                  fit_plane=not fix_plane, focal_px=focal_px, stamps=stamps, camera_name=camera_name,
                                  progress=progress, fit_mounting=fit_mounting)
            if as_json:
                echo_json({"path": str(out), **rep})
            elif not quiet:
                p = rep["parameters"]
                for w in rep["warnings"]:
                    typer.echo(f"warning: {w}", err=True)
                typer.echo(f"wrote {Path(out) / 'camera_info.yaml'}: {model.value} at known poses, "
                           f"{rep['observations']['used']} observations of {rep['tracks']['points_solved']} points "
                           f"in {rep['frames']['used']} views, RMS {rep['rms_px']:.3f} px, fx {p['fx_px']:.2f} "
                           f"+- {rep['std']['fx_px']:.2f} fy {p['fy_px']:.2f} cx {p['cx_px']:.2f} "
                           f"cy {p['cy_px']:.2f} px, plane z {rep['plane_z_m']:.4f} m")
                if rep["mounting"]["fitted"]:
                    arm = ", ".join(f"{100 * a:.1f}" for a in rep["mounting"]["lever_arm_m"])
                    rot = ", ".join(f"{a:.2f}" for a in rep["mounting"]["correction_rotation_deg"])
                    typer.echo(f"mounting: lever arm ({arm}) cm in the body, rotation correction ({rot}) deg")
            return

        pattern = parse_board(board)
        with progress_counter("calibrate", Path(source).name or source, quiet, unit="frames") as progress:
            res = run_calibration(source, out, pattern, square_m=square_m, model=model.value, every=every,
                                  max_frames=max_frames, min_views=min_views, larger=larger, camera_name=camera_name,
                                  progress=progress)
        r = res.report
        f = r["frames"]
        if f["unreadable"] and not quiet:
            typer.echo(f"skipped {f['unreadable']} unreadable frames (e.g. {', '.join(f['unreadable_names'][:3])})",
                       err=True)
        if as_json:
            echo_json({"path": str(res.out), **r})
        elif not quiet:
            p = r["parameters"]
            typer.echo(f"wrote {res.out / 'camera_info.yaml'}: {model.value}, {f['used']} views used "
                       f"({f['board_found']} with the board in {f['read']} frames, {f['rejected_outliers']} rejected), "
                       f"RMS {r['rms_px']:.3f} px, fx {p['fx_px']:.2f} fy {p['fy_px']:.2f} cx {p['cx_px']:.2f} "
                       f"cy {p['cy_px']:.2f} px, coverage {100 * r['coverage']['fraction']:.0f} %")
