"""Render what a fgslam rerun recording shows at one instant as a PNG, without the rerun viewer (no GPU needed).

It reads the ``.rrd`` back with rerun's chunk reader (:func:`fgslam.viz.rerun_view.recording_rows`) and draws,
at the time ``--time`` (default: the end):

- a top view (x-y): the fused, navdata-only and visual paths logged up to then, the recorded trajectories
  (ground truth, compare methods), the landmarks, the keyframe camera frusta (footprint of the image plane) and
  the latest position covariance (3-sigma ellipse, its x-y projection);
- the camera image with the tracks and their motion and the target outline, as logged (``world/camera/*``);
- y(t) of every path (the thesis's translation axis), with the chosen instant marked.

    python benchmarks/render_rrd_snapshot.py RUN/recording.rrd --out snapshot.png [--time 4.0] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

Rows = dict[str, list[tuple[int | None, dict[str, Any]]]]


def _latest(rows: list[tuple[int | None, dict[str, Any]]], t_ns: int, component: str) -> tuple[int | None, Any]:
    """The last value of ``component`` logged at or before ``t_ns`` (static values count as always)."""
    best: tuple[int | None, Any] = (None, None)
    for t, comps in rows:
        if component in comps and (t is None or t <= t_ns):
            best = (t, comps[component])
    return best


def _rgb(packed: int) -> tuple[float, float, float]:
    """rerun's packed 0xRRGGBBAA colour as matplotlib RGB."""
    return ((packed >> 24) & 255) / 255, ((packed >> 16) & 255) / 255, ((packed >> 8) & 255) / 255


def snapshot(rows: Rows, t_ns: int) -> dict[str, Any]:
    """What the recording shows at ``t_ns``: paths, landmarks, keyframes, covariance, image, time series."""
    import cv2

    paths: dict[str, dict[str, Any]] = {}
    for entity, rs in rows.items():
        parts = entity.strip("/").split("/")
        if len(parts) == 4 and parts[0] == "world" and parts[2] == "path" and parts[1] in ("fused", "navdata"):
            name = parts[1]
        elif len(parts) == 3 and parts[:2] == ["world", "visual"]:
            name = "visual"
        elif len(parts) == 4 and parts[:2] == ["world", "trajectories"] and parts[3] == "path":
            name = parts[2]
        else:
            continue
        for t, comps in rs:
            if (t is None or t <= t_ns) and ("LineStrips3D:strips" in comps or "Points3D:positions" in comps):
                pts = comps["LineStrips3D:strips"][0] if "LineStrips3D:strips" in comps else comps["Points3D:positions"]
                colour = (comps.get("LineStrips3D:colors") or comps.get("Points3D:colors") or [0x808080FF])[0]
                d = paths.setdefault(name, {"segments": [], "colour": _rgb(colour)})
                d["segments"].append((t or 0, np.asarray(pts, dtype=float).reshape(-1, 3)))
    for d in paths.values():
        d["segments"].sort(key=lambda s: s[0])
        d["xyz"] = np.vstack([s[1] for s in d["segments"]])
    landmarks = _latest(rows.get("/world/landmarks", []), t_ns, "Points3D:positions")[1]
    keyframes = []
    K = None
    for entity, rs in rows.items():
        parts = entity.strip("/").split("/")
        if len(parts) == 3 and parts[:2] == ["world", "keyframes"] and parts[2].isdigit():
            t, tr = _latest(rs, t_ns, "Transform3D:translation")
            _, m3 = _latest(rs, t_ns, "Transform3D:mat3x3")
            _, k9 = _latest(rs, t_ns, "Pinhole:image_from_camera")
            _, res = _latest(rs, t_ns, "Pinhole:resolution")
            if tr is not None and m3 is not None and t is not None:
                keyframes.append((np.asarray(tr[0]), np.asarray(m3[0]).reshape(3, 3, order="F")))
                if k9 is not None:
                    K = (np.asarray(k9[0]).reshape(3, 3, order="F"), np.asarray(res[0]) if res else None)
    cov = None
    rs = rows.get("/world/covariance", [])
    t_c, centers = _latest(rs, t_ns, "Ellipsoids3D:centers")
    if centers:
        half = _latest(rs, t_ns, "Ellipsoids3D:half_sizes")[1]
        quat = _latest(rs, t_ns, "Ellipsoids3D:quaternions")[1]
        cov = {"t_ns": t_c, "center": np.asarray(centers[0]), "half": np.asarray(half[0]),
               "quat_xyzw": np.asarray(quat[0]) if quat else np.array([0.0, 0.0, 0.0, 1.0])}
    t_img, blob = _latest(rows.get("/world/camera/image", []), t_ns, "EncodedImage:blob")
    image = None
    if blob:
        image = cv2.imdecode(np.asarray(blob[0], dtype=np.uint8), cv2.IMREAD_COLOR)
    # the tracks logged with that image (points and their motion), and the target outline when shown
    t_img_ns = t_img if t_img is not None else t_ns
    tracks: dict[str, Any] | None = None
    t_tr, uv = _latest(rows.get("/world/camera/tracks", []), t_img_ns, "Points2D:positions")
    if uv is not None and t_tr == t_img:
        colours = _latest(rows.get("/world/camera/tracks", []), t_img_ns, "Points2D:colors")[1]
        tracks = {"uv": np.asarray(uv, dtype=float).reshape(-1, 2),
                  "colours": [_rgb(c) for c in colours] if colours and len(colours) == len(uv) else None}
        t_m, origins = _latest(rows.get("/world/camera/motion", []), t_img_ns, "Arrows2D:origins")
        vectors = _latest(rows.get("/world/camera/motion", []), t_img_ns, "Arrows2D:vectors")[1]
        if t_m == t_img and origins:
            tracks["motion"] = (np.asarray(origins, dtype=float), np.asarray(vectors, dtype=float))
    target = None
    rs = rows.get("/world/camera/target", [])
    if rs:
        last = [r for r in rs if r[0] is not None and r[0] <= t_img_ns]
        if last and "LineStrips2D:strips" in last[-1][1]:
            target = np.asarray(last[-1][1]["LineStrips2D:strips"][0], dtype=float)
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for entity, rs in rows.items():
        if entity.startswith("/plots/y/"):
            ts = np.array([t for t, c in rs if t is not None and "Scalars:scalars" in c], dtype=float) / 1e9
            ys = np.array([c["Scalars:scalars"][0] for t, c in rs if t is not None and "Scalars:scalars" in c])
            series[entity.split("/")[-1]] = (ts, ys)
    return {"paths": paths, "landmarks": None if landmarks is None else np.asarray(landmarks, dtype=float),
            "keyframes": keyframes, "K": K, "covariance": cov, "image": image, "image_t_ns": t_img,
            "tracks": tracks, "target": target,
            "series": series}


def _footprint(centre: np.ndarray, R_world_cam: np.ndarray, K: np.ndarray, size: np.ndarray, d_m: float
               ) -> np.ndarray:
    """The image corners at ``d_m`` along the optical axis, in the world (the frustum's far rectangle)."""
    w, h = (float(size[0]), float(size[1])) if size is not None else (2 * K[0, 2], 2 * K[1, 2])
    uv = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1], [0, 0, 1]], dtype=float)
    rays = (np.linalg.inv(K) @ uv.T).T * d_m
    return centre + rays @ R_world_cam.T


def render(snap: dict[str, Any], t_ns: int, out: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    from fgslam.geometry import rot_from_quat_wxyz

    fig = plt.figure(figsize=(16, 9))
    gs = fig.add_gridspec(2, 2, width_ratios=[1.0, 1.25], height_ratios=[1.3, 1.0])
    ax = fig.add_subplot(gs[:, 0])
    if snap["landmarks"] is not None and len(snap["landmarks"]):
        lm = snap["landmarks"]
        ax.scatter(lm[:, 0], lm[:, 1], s=3, c="0.6", label=f"landmarks ({len(lm)})", zorder=1)
    for name, d in snap["paths"].items():
        xyz = d["xyz"]
        lw = 2.2 if name == "fused" else 1.2
        if name == "visual":
            ax.plot(xyz[:, 0], xyz[:, 1], ".", ms=3, color=d["colour"], label=f"{name} ({len(xyz)})", zorder=3)
        else:
            ax.plot(xyz[:, 0], xyz[:, 1], "-", color=d["colour"], label=f"{name} ({len(xyz)})", zorder=2, lw=lw)
    if snap["K"] is not None:
        K, size = snap["K"]
        for i, (c, R) in enumerate(snap["keyframes"]):
            fp = _footprint(c, R, K, size, 0.1)
            ax.plot(fp[:, 0], fp[:, 1], "-", color=(0.85, 0.75, 0.0), lw=0.8,
                    label=f"keyframe frusta ({len(snap['keyframes'])})" if i == 0 else None, zorder=4)
            ax.plot(*c[:2], "^", color=(0.85, 0.75, 0.0), ms=4, zorder=4)
    cov = snap["covariance"]
    if cov is not None:
        q = cov["quat_xyzw"]
        R = rot_from_quat_wxyz(np.array([q[3], q[0], q[1], q[2]]))
        M = (R @ np.diag(cov["half"] ** 2) @ R.T)[:2, :2]
        w, V = np.linalg.eigh(M)
        ang = float(np.degrees(np.arctan2(V[1, 1], V[0, 1])))
        scale = 10.0
        ax.add_patch(Ellipse(cov["center"][:2], 2 * scale * np.sqrt(w[1]), 2 * scale * np.sqrt(w[0]), angle=ang,
                             fill=False, color="m", lw=1.5, zorder=5,
                             label=f"3σ position covariance x{scale:g} (σ {1e3 * np.sqrt(w[1]) / 3:.1f} mm)"))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"top view at t = {t_ns / 1e9:.2f} s")
    axi = fig.add_subplot(gs[0, 1])
    if snap["image"] is not None:
        axi.imshow(snap["image"][:, :, ::-1])
        tr = snap["tracks"]
        n_tracks = 0
        if tr is not None:
            n_tracks = len(tr["uv"])
            if "motion" in tr:
                o, v = tr["motion"]
                axi.quiver(o[:, 0], o[:, 1], v[:, 0], v[:, 1], angles="xy", scale_units="xy", scale=1.0,
                           color=(0.0, 0.47, 1.0), width=0.002)
            axi.scatter(tr["uv"][:, 0], tr["uv"][:, 1], s=6, c=tr["colours"] or "lime")
        if snap["target"] is not None:
            axi.plot(snap["target"][:, 0], snap["target"][:, 1], "-", color="m", lw=2)
        axi.set_xlim(0, snap["image"].shape[1])
        axi.set_ylim(snap["image"].shape[0], 0)
        axi.set_title(f"world/camera (t = {snap['image_t_ns'] / 1e9:.2f} s): {n_tracks} tracks, green = landmarks, "
                      "yellow = not yet mapped, blue = motion since the previous frame", fontsize=9)
    else:
        axi.text(0.5, 0.5, "no image logged", ha="center")
    axi.axis("off")
    axs = fig.add_subplot(gs[1, 1])
    colours = {n: d["colour"] for n, d in snap["paths"].items()}
    for name, (ts, ys) in snap["series"].items():
        axs.plot(ts, ys, "." if name == "visual" else "-", ms=2, color=colours.get(name), label=name)
    axs.axvline(t_ns / 1e9, color="k", lw=0.8, ls="--")
    axs.set_xlabel("t [s]")
    axs.set_ylabel("y [m]")
    axs.grid(alpha=0.3)
    axs.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from fgslam.errors import FgslamError
    from fgslam.viz.rerun_view import recording_rows

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="PNG to write (default: beside the .rrd)")
    ap.add_argument("--time", type=float, default=None, help="instant in s on the 't' timeline (default: the end)")
    ap.add_argument("--json", action="store_true", help="print what was drawn as JSON")
    a = ap.parse_args(argv)
    try:
        rows = recording_rows(a.rrd)
    except FgslamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    t_all = [t for rs in rows.values() for t, _ in rs if t is not None]
    if not t_all:
        print(f"error: {a.rrd}: nothing on the timeline", file=sys.stderr)
        return 1
    t_ns = int(a.time * 1e9) if a.time is not None else max(t_all)
    snap = snapshot(rows, t_ns)
    out = a.out or a.rrd.with_name(a.rrd.stem + "_snapshot.png")
    size_mb = a.rrd.stat().st_size / 1e6
    render(snap, t_ns, out, f"{a.rrd} ({size_mb:.1f} MB, {len(rows)} entities)")
    summary = {"rrd": str(a.rrd), "png": str(out), "t_s": t_ns / 1e9, "rrd_mb": size_mb, "entities": len(rows),
               "paths": {n: len(d["xyz"]) for n, d in snap["paths"].items()},
               "landmarks": 0 if snap["landmarks"] is None else len(snap["landmarks"]),
               "keyframes": len(snap["keyframes"]), "covariance": snap["covariance"] is not None,
               "image": None if snap["image"] is None else list(snap["image"].shape),
               "tracks": 0 if snap["tracks"] is None else len(snap["tracks"]["uv"]),
               "target": snap["target"] is not None}
    print(json.dumps(summary, indent=2) if a.json else f"wrote {out}: {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
