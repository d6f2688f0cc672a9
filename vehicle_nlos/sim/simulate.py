"""Render a scenario into a drive: video, ``drive.yaml`` (via `vehicle_nlos.drive`) and ``truth.json``.

Ground truth per frame (``shared/spec/drive-format.md``): each person's position,
bearing ``b = atan2(-X, Y)`` (deg), distance to the corner, direct line of sight
from the camera centre (``los``) and, as extras, the number of pixels showing the
person; per frame the exact image-to-ground homography. ``drive.yaml`` gets the
first frame's homography computed from a pose with a small seeded calibration
error (``calibration_error``), as a real calibration would have. A right-hand corner
(``side: right``) is the left-hand drive mirrored: frames flipped, homographies
composed with the flip (`mirror`).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Callable

import numpy as np

from vehicle_nlos import drive as drive_format
from vehicle_nlos.sim.camera import Rig, image_to_ground, rotation
from vehicle_nlos.sim.codec import VideoWriter
from vehicle_nlos.sim.render import Renderer
from vehicle_nlos.sim.scenario import Scenario
from vehicle_nlos.sim.sensor import Sensor

Progress = Callable[[int, int], None]


def make_renderer(sc: Scenario) -> tuple[Renderer, Sensor]:
    rig = Rig(sc.camera, sc.vehicle, sc.vibration, sc.seed)
    return Renderer(sc.scene, sc.camera, rig, sc.seed), Sensor(sc.sensor, sc.seed)


def calibrated_homography(sc: Scenario, renderer: Renderer) -> np.ndarray:
    """First-frame image-to-ground homography as a calibration with the scenario's error would give."""
    rng = np.random.default_rng([sc.seed, 17])
    err = sc.calibration_error
    d_yaw, d_pitch, d_roll = rng.normal(0.0, err.angle_deg, size=3)
    d_h = rng.normal(0.0, err.height)
    cam = sc.camera
    R = rotation(cam.yaw_deg + d_yaw, cam.pitch_deg + d_pitch, cam.roll_deg + d_roll)
    c = renderer.rig.pose(0.0).c + np.array([0.0, 0.0, d_h])
    return image_to_ground(renderer.K, R, c)


def mirror(sc: Scenario, H: np.ndarray) -> np.ndarray:
    """``H`` (image to ground) for the scenario's side: a right-hand corner's frames are flipped left to
    right, so its pixel ``u`` is the left-hand pixel ``W - 1 - u`` (``H`` is returned as it is for the left).

    Exact, because the principal point is the image centre (`CameraSpec.K`): the flipped frame is
    what a camera yawed right sees of the mirrored street.
    """
    if sc.side == "left":
        return H
    M = H @ np.array([[-1.0, 0.0, sc.camera.width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return M / M[2, 2]


def _row(t: float, x: float, y: float, los: bool, pixels: int) -> dict:
    return {"t": round(t, 6), "x": round(x, 4), "y": round(y, 4),
            "bearing": round(math.degrees(math.atan2(-x, y)), 3), "dist": round(math.hypot(x, y), 4),
            "los": bool(los), "pixels": int(pixels)}


def render_drive(sc: Scenario, outdir: str | Path, progress: Progress | None = None,
                 max_frames: int | None = None) -> Path:
    """Render ``sc`` into ``outdir`` (created); returns the drive.yaml path."""
    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    renderer, sensor = make_renderer(sc)
    n = sc.frames if max_frames is None else min(sc.frames, max_frames)
    video = outdir / f"video{sc.codec.suffix}"
    partial = outdir / f".partial{sc.codec.suffix}"  # replaced atomically: readers never see half a drive
    writer = VideoWriter(partial, sc.codec, sc.camera.width, sc.camera.height, sc.fps)
    rows: list[list[dict]] = [[] for _ in sc.scene.people]
    cams = []
    try:
        for k in range(n):
            t = k / sc.fps
            frame = renderer.render(t)
            image = sensor.expose(frame.radiance, t)
            writer.write(np.ascontiguousarray(image[:, ::-1]) if sc.side == "right" else image)
            for i, person in enumerate(sc.scene.people):
                x, y = person.position(t)
                rows[i].append(_row(t, x, y, frame.person_los[i], frame.person_pixels[i]))
            H = mirror(sc, frame.pose.image_to_ground(renderer.K))
            cams.append({"t": round(t, 6), "image_to_ground": H.tolist()})
            if progress:
                progress(k + 1, n)
    except BaseException:
        writer.close()
        partial.unlink(missing_ok=True)
        raise
    writer.close()
    for stale in outdir.glob("video.*"):
        if stale != video:
            stale.unlink()
    os.replace(partial, video)
    people = []
    for r in rows:
        emerge = next((row["t"] for row in r if row["los"]), None)
        people.append({"t_emerge": emerge, "rows": r})
    truth = {"scenario": sc.name, "expect": sc.expect, "description": sc.description,
             "fps": sc.fps, "frames": n, "people": people, "camera": cams}
    (outdir / "truth.json").write_text(json.dumps(truth, separators=(",", ":")) + "\n")
    cam = sc.camera
    d = drive_format.Drive(path=outdir / "drive.yaml", video=video, fps=sc.fps,
                           image_to_ground=mirror(sc, calibrated_homography(sc, renderer)),
                           camera=drive_format.CameraInfo(width=cam.width, height=cam.height, K=cam.K))
    return drive_format.save(d)
