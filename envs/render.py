"""Off-screen rendering of the approach for `render_mode="rgb_array"` (lerobot-eval's videos).

Drawn with Pillow in a fixed oblique projection of the LVLH frame. lerobot-eval renders every env
of a batch at every step, so the frame is built incrementally: the background and the path so far
live on a cached layer that gains the newest segment each step (redrawn only when the view's
scale changes or a new episode starts), and each frame copies it and adds the deputy's pose —
about 0.5 ms a frame at any episode length, where redrawing the whole path cost 4-10 ms.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .dynamics import quat_rotate

# Oblique view: image-right, image-up components of the LVLH unit vectors x, y, z.
_VIEW = np.array([[0.87, -0.35], [0.0, 0.94], [-0.50, -0.35]])
_AXIS_COLOURS = ((220, 50, 50), (40, 170, 40), (50, 90, 230))  # x, y, z


class ApproachRenderer:
    """The trajectory (LVLH), the chief's axes at the origin with its keep-out circle and
    docking port, and the deputy's body axes at its current pose; auto-scaled to the path."""

    def __init__(self, target_position: np.ndarray, keep_out_radius: float, size_px: int = 384):
        self._target = np.asarray(target_position, dtype=float)
        self._keep_out = keep_out_radius
        self._size = size_px
        self._layer: Image.Image | None = None  # background + the path's first `_drawn` points
        self._drawn = 0
        self._extent = 0.0  # max |coordinate| over the path so far (m)
        self._font = ImageFont.load_default_imagefont()  # bitmap: 20x faster than the vector default

    def _px(self, points: np.ndarray, scale: float) -> list[float]:
        """Pixel coordinates (flat u, v list) of LVLH points (…, 3) in m."""
        uv = np.atleast_2d(points) @ _VIEW * scale
        uv[:, 0] = self._size / 2 + uv[:, 0]
        uv[:, 1] = self._size / 2 - uv[:, 1]
        return uv.ravel().tolist()

    def _background(self, scale: float, span: float) -> Image.Image:
        img = Image.new("RGB", (self._size, self._size), (12, 14, 28))
        d = ImageDraw.Draw(img)
        arm = 0.15 * span
        for axis, colour in zip(np.eye(3), _AXIS_COLOURS):  # chief = LVLH axes
            d.line(self._px(np.stack([np.zeros(3), axis * arm]), scale), fill=colour, width=2)
        cu, cv = self._px(np.zeros(3), scale)
        r = self._keep_out * scale
        d.ellipse([cu - r, cv - r, cu + r, cv + r], outline=(150, 150, 150))
        tu, tv = self._px(self._target, scale)
        d.rectangle([tu - 3, tv - 3, tu + 3, tv + 3], outline=(255, 215, 0))
        if self._size >= 256:
            d.text((6, self._size - 16), "x along-track (red), y radial (green), z (blue)", fill=(160, 160, 160),
                   font=self._font)
        return img

    def draw(self, positions, quaternion, time_s: float) -> np.ndarray:
        """The frame (size, size, 3) uint8 after `positions` (the episode's path so far, a growing
        sequence of (3,) LVLH positions in m; its last entry is now), attitude `quaternion`
        (scalar-first) and time `time_s` (s)."""
        n = self._size
        if len(positions) < self._drawn:  # a new episode
            self._layer, self._drawn, self._extent = None, 0, 0.0
        new = np.asarray(positions[self._drawn:], dtype=float).reshape(-1, 3)
        extent = max(self._extent, float(np.abs(new).max()) if len(new) else 0.0)
        if self._layer is not None and extent > self._extent:  # the view zooms out: redraw the path
            self._layer, self._drawn = None, 0
            new = np.asarray(positions, dtype=float).reshape(-1, 3)
        self._extent = extent
        span = max(extent, 3.0) * 1.15
        scale = 0.45 * n / span
        if self._layer is None:
            self._layer = self._background(scale, span)
        if self._drawn and len(new):  # join the path drawn so far to the new points
            new = np.concatenate([np.asarray(positions[self._drawn - 1], dtype=float)[None], new])
        if len(new) > 1:
            ImageDraw.Draw(self._layer).line(self._px(new, scale), fill=(90, 170, 255), width=1)
        self._drawn = len(positions)

        img = self._layer.copy()
        d = ImageDraw.Draw(img)
        arm = 0.15 * span
        pos = np.asarray(positions[-1], dtype=float)
        for axis, colour in zip(np.eye(3), _AXIS_COLOURS):  # deputy body axes
            tip = np.asarray(quat_rotate(np.asarray(quaternion).tolist(), (axis * 0.6 * arm).tolist()))
            d.line(self._px(np.stack([pos, pos + tip]), scale), fill=colour, width=2)
        dist = float(np.linalg.norm(pos - self._target))
        d.text((4, 4), f"t={time_s:.1f} s  d={dist:.3f} m", fill=(230, 230, 230), font=self._font)
        return np.asarray(img)

    def close(self) -> None:
        pass
