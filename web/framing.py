"""A camera that frames the scene in whatever canvas a browser gives it.

The canvas between the page's two panels is wide on a 1920×1080 screen and narrower than tall on
a 1280×720 one, so one fixed camera crops one or the other. Each browser reports its canvas size
with its camera; :func:`frame` then places the camera, along a fixed viewing direction, so that
every point of interest lands inside the canvas, with room for the labels drawn next to some of
them (their size is in screen pixels, not in metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Keep:
    """A world point to keep in view, with the screen pixels it needs around it.

    Attributes:
        point: World position (m).
        left, right, up, down: Pixels the point's drawing takes on each side of it (a label
            anchored at its bottom centre needs half its width left and right and its height up).
    """

    point: tuple[float, float, float]
    left: float = 0.0
    right: float = 0.0
    up: float = 0.0
    down: float = 0.0


def _basis(direction: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, forward) of a camera looking along ``-direction`` with ``up`` kept up."""
    forward = -direction / np.linalg.norm(direction)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward), forward


def project(keep: list[Keep], position: np.ndarray, look_at: np.ndarray, up: np.ndarray, fov: float,
            width: int, height: int) -> list[tuple[float, float, float, float]]:
    """Each kept point's pixel box ``(left, top, right, bottom)`` in a ``width`` × ``height`` canvas.

    Args:
        keep: The points.
        position, look_at, up: The camera.
        fov: Vertical field of view (rad).
        width, height: Canvas size (px).
    """
    r, u, f = _basis(np.asarray(position, float) - np.asarray(look_at, float), np.asarray(up, float))
    ty = math.tan(fov / 2)
    tx = ty * width / height
    boxes = []
    for k in keep:
        d = np.asarray(k.point, float) - position
        z = float(d @ f)
        x = float(d @ r) / (z * tx) if z > 0 else math.inf
        y = float(d @ u) / (z * ty) if z > 0 else math.inf
        px, py = (x + 1) / 2 * width, (1 - y) / 2 * height
        boxes.append((px - k.left, py - k.up, px + k.right, py + k.down))
    return boxes


def frame(keep: list[Keep], direction: tuple[float, float, float], fov: float, width: int, height: int,
          margin_px: float = 12.0, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Camera ``(position, look_at)`` along ``direction`` that shows every kept point and its pixels.

    The look-at point is shifted so the drawing sits centred in the canvas, and the distance is the
    smallest (found by bisection) at which every pixel box lies ``margin_px`` inside the canvas. A
    canvas too small for the pixel boxes alone gets the farthest camera tried (the points centred).
    Moving the camera away brings the points together, never their pixel boxes' sizes down: two
    labels that overlap at the nearest camera that fits overlap at every farther one, so whether
    they stand apart is a matter of their size, not of the camera (see ``web.app.LABEL_CHARS``).

    Args:
        keep: Points to keep in view.
        direction: From the look-at point towards the camera (any length).
        fov: Vertical field of view (rad).
        width, height: Canvas size (px).
        margin_px: Free pixels kept at each edge.
        up: The world's up direction.
    """
    pts = np.array([k.point for k in keep], float)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    upv = np.asarray(up, float)
    r, u, _ = _basis(d, upv)
    span = float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=1))) or 1.0
    centre = pts.mean(axis=0)

    def fits(look_at: np.ndarray, dist: float) -> bool:
        boxes = project(keep, look_at + dist * d, look_at, upv, fov, width, height)
        return all(b[0] >= margin_px and b[1] >= margin_px and b[2] <= width - margin_px
                   and b[3] <= height - margin_px for b in boxes)

    def nearest(look_at: np.ndarray) -> float:
        lo, hi = 0.1 * span, 100.0 * span
        if not fits(look_at, hi):
            return hi
        for _ in range(40):
            mid = math.sqrt(lo * hi)
            lo, hi = (lo, mid) if fits(look_at, mid) else (mid, hi)
        return hi

    look_at = centre
    for _ in range(4):
        # Centre the drawing's pixel bounding box: shift the look-at point in the view plane by
        # the box's offset from the canvas centre, converted back to metres at that distance.
        dist = nearest(look_at)
        boxes = np.array(project(keep, look_at + dist * d, look_at, upv, fov, width, height))
        off_x = (boxes[:, 0].min() + boxes[:, 2].max()) / 2 - width / 2
        off_y = (boxes[:, 1].min() + boxes[:, 3].max()) / 2 - height / 2
        metres_per_px = 2 * dist * math.tan(fov / 2) / height
        look_at = look_at + off_x * metres_per_px * r - off_y * metres_per_px * u
    dist = nearest(look_at)
    return look_at + dist * d, look_at
