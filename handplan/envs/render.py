"""`render_mode="rgb_array"` frames of the environments, drawn with numpy alone.

A frame shows the hand frame with the palm at the top (y grows away from the
palm, down the image, as the hand hangs): obstacles in grey, the goal's
tolerance disc in green, the fingers (from the row's markers) in blue, the
object at its pose in orange. What a row does not hold is left out: a
model-backed environment's rows carry no markers unless the model predicts
them, and then the fingers are not drawn.
"""

from __future__ import annotations

import numpy as np

from handplan.viz.drawing import drawing_outline, finger_bases, finger_polylines, outlines_at, palm_strip

BACKGROUND = (245, 245, 240)
OBSTACLE = (150, 150, 150)
GOAL = (140, 210, 140)
FINGER = (60, 90, 170)
PALM = (40, 40, 40)
OBJECT = (230, 130, 40)
#: margin (mm) around the hand and the task when framing the picture
MARGIN = 15.0


class FrameRenderer:
    """Draws RUM rows of one task as (height, width, 3) uint8 frames."""

    def __init__(self, hand, profile, goal, obstacles=(), workspace=None, width: int = 320):
        self.hand, self.goal = hand, goal
        self.outline = drawing_outline(profile)
        self.obstacles = [np.asarray(o.polygon, dtype=float) for o in obstacles]
        reach = max(f.proximal_length + f.distal_length for f in hand.fingers)
        bases = finger_bases(hand)
        xs = [bases[:, 0].min() - reach, bases[:, 0].max() + reach, goal.position[0]]
        ys = [bases[:, 1].min(), bases[:, 1].max() + reach, goal.position[1]]
        if workspace is not None:
            xs += list(workspace.x)
            ys += list(workspace.y)
        self.x0, self.x1 = min(xs) - MARGIN, max(xs) + MARGIN
        self.y0, self.y1 = min(ys) - MARGIN, max(ys) + MARGIN
        self.mm_per_px = (self.x1 - self.x0) / width
        height = int(round((self.y1 - self.y0) / self.mm_per_px))
        # pixel centres in mm: column -> x, row -> y (row 0 at the palm side)
        px = self.x0 + (np.arange(width) + 0.5) * self.mm_per_px
        py = self.y0 + (np.arange(height) + 0.5) * self.mm_per_px
        self.X, self.Y = np.meshgrid(px, py)
        self.background = np.empty((height, width, 3), dtype=np.uint8)
        self.background[:] = BACKGROUND
        for poly in self.obstacles:
            self.background[self._inside(poly)] = OBSTACLE
        gx, gy = goal.position
        self.background[np.hypot(self.X - gx, self.Y - gy) <= max(goal.tolerance, 2 * self.mm_per_px)] = GOAL
        self.background[self._near_polyline(palm_strip(hand), 2.0)] = PALM

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.background.shape

    def frame(self, row) -> np.ndarray:
        img = self.background.copy()
        row = np.asarray(row, dtype=float)
        fingers = finger_polylines(row[None, :], self.hand)[0]
        for i, finger in enumerate(fingers):
            if np.all(np.isfinite(finger)):
                img[self._near_polyline(finger, self.hand.fingers[i].link_width / 2.0)] = FINGER
        if np.all(np.isfinite(row[:2])):
            poly = outlines_at(self.outline, row[None, :3])[0]
            img[self._inside(poly)] = OBJECT
        return img

    def _inside(self, polygon: np.ndarray) -> np.ndarray:
        """Pixels inside a (closed or open) simple polygon: the even-odd rule over its edges."""
        p = np.asarray(polygon, dtype=float)
        if np.allclose(p[0], p[-1]):
            p = p[:-1]
        inside = np.zeros(self.X.shape, dtype=bool)
        q = np.roll(p, -1, axis=0)
        for (ax, ay), (bx, by) in zip(p, q):
            crosses = (ay > self.Y) != (by > self.Y)
            with np.errstate(divide="ignore", invalid="ignore"):
                x_at = ax + (self.Y - ay) * (bx - ax) / (by - ay)
            inside ^= crosses & (self.X < x_at)
        return inside

    def _near_polyline(self, points: np.ndarray, half_width: float) -> np.ndarray:
        """Pixels within `half_width` mm of a polyline."""
        near = np.zeros(self.X.shape, dtype=bool)
        for a, b in zip(points[:-1], points[1:]):
            d = b - a
            L2 = float(d @ d) or 1e-12
            t = np.clip(((self.X - a[0]) * d[0] + (self.Y - a[1]) * d[1]) / L2, 0.0, 1.0)
            near |= np.hypot(self.X - (a[0] + t * d[0]), self.Y - (a[1] + t * d[1])) <= half_width
        return near

