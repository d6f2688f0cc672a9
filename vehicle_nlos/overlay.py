"""The calibration check picture: a frame with the observation region and the corner drawn in.

A user looks at it once to see that ``corner.image_to_ground`` is right: the
quarter annulus must lie flat on the floor at the foot of the corner edge, its
straight side along the base of the visible wall.
"""

from __future__ import annotations

import cv2
import numpy as np

from vehicle_nlos import geometry
from vehicle_nlos.drive import Drive
from vehicle_nlos.errors import SourceError

REGION_COLOUR = (0, 200, 255)  # BGR: amber
WALL_COLOUR = (255, 160, 0)
CORNER_COLOUR = (0, 0, 255)


def draw(image: np.ndarray, H: np.ndarray, region: geometry.Region) -> np.ndarray:
    """A BGR copy of ``image`` with the region outline, the wall base and the corner marked."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    outline = geometry.region_outline_px(H, region)
    if np.all(np.isfinite(outline)):
        cv2.polylines(out, [np.round(outline).astype(np.int32)], True, REGION_COLOUR, 2, cv2.LINE_AA)
    u, v, _ = geometry.ground_to_pixels(H, np.array([0.0, 0.0]), np.array([0.0, -region.rho_max]))
    if np.all(np.isfinite([u, v])):
        cv2.line(out, (int(round(u[0])), int(round(v[0]))), (int(round(u[1])), int(round(v[1]))),
                 WALL_COLOUR, 2, cv2.LINE_AA)
        cv2.drawMarker(out, (int(round(u[0])), int(round(v[0]))), CORNER_COLOUR, cv2.MARKER_CROSS, 24, 2)
    for row, (text, colour) in enumerate(((f"observation region rho {region.rho_min:g}-{region.rho_max:g} m",
                                           REGION_COLOUR), ("base of the visible wall (Y < 0)", WALL_COLOUR),
                                          ("corner (the ground frame's origin)", CORNER_COLOUR))):
        cv2.putText(out, text, (10, 24 + 22 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2, cv2.LINE_AA)
    return out


def first_frame(drive: Drive) -> np.ndarray:
    """The drive's first frame (BGR), through the same sources replay uses."""
    from vehicle_nlos.camera import source_for_drive

    with source_for_drive(drive, encoding="bgr8") as src:
        while (frame := src.read()) is not None:
            if frame.valid:
                return frame.image
    raise SourceError(f"{drive.video}: no decodable frame")
