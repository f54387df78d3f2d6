"""Charts on pillow + numpy, for `gimdiff plot`: axes with a linear or log-scaled y, tick labels,
polylines, dashed markers, text, and pictures pasted in. No matplotlib, so the base install draws
them too.

Everything is drawn `SCALE` times larger and downsampled once with a Lanczos filter at the end
(`Canvas.finish`): pillow's lines and text have no antialiasing of their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

SCALE = 2
INK, GRID, FRAME = (34, 34, 34), (228, 228, 228), (150, 150, 150)
# Series colours (the tab10 palette, which stays apart in print and for most colour vision).
COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


@lru_cache(maxsize=16)
def font(size: int):
    """pillow's built-in scalable font at `size` px (its bitmap font on pillow < 10.1)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # pillow < 10.1 has no sized default font
        return ImageFont.load_default()


def nice_ticks(lo: float, hi: float, count: int = 6) -> list[float]:
    """Round tick values (1, 2 or 5 x 10^k apart) covering [lo, hi] with about `count` ticks."""
    if not hi > lo:
        return [lo]
    raw = (hi - lo) / count
    step = min((m * 10 ** math.floor(math.log10(raw)) for m in (1, 2, 5, 10)), key=lambda s: abs(s - raw))
    first = math.ceil(lo / step - 1e-9) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def log_ticks(lo: float, hi: float) -> list[float]:
    """Decades in [lo, hi] (lo > 0), with 2 and 5 x each decade when fewer than three decades show."""
    decades = range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
    marks = (1,) if math.log10(hi / lo) > 3 else (1, 2, 5)
    return [m * 10.0 ** d for d in decades for m in marks if lo <= m * 10.0 ** d <= hi]


def tick_label(v: float) -> str:
    """A tick value in few characters: 2000 -> 2k, 0.0005 -> 5e-4, 0.2 -> 0.2."""
    if v == 0:
        return "0"
    if abs(v) >= 1000 and v == round(v):
        return f"{v / 1000:g}k"
    if abs(v) < 0.01:
        mantissa, exponent = f"{v:.0e}".split("e")
        return f"{mantissa}e{int(exponent)}"
    return f"{v:.3g}"


@dataclass(frozen=True)
class Axes:
    """A plotting area: `box` (x0, y0, x1, y1) in output pixels, data ranges, y log-scaled or not."""

    box: tuple[int, int, int, int]
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    log_y: bool = False

    def to_pixels(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Data (N,) x and y -> (N, 2) float output pixel coordinates (y grows downwards)."""
        x0, y0, x1, y1 = self.box
        (a, b), (c, d) = self.x_range, self.y_range
        if self.log_y:
            y, c, d = np.log10(y), math.log10(c), math.log10(d)
        px = x0 + (np.asarray(x, float) - a) / ((b - a) or 1.0) * (x1 - x0)
        py = y1 - (np.asarray(y, float) - c) / ((d - c) or 1.0) * (y1 - y0)
        return np.stack([px, py], axis=-1)


class Canvas:
    """A white RGB picture of `width` x `height` output pixels; coordinates are output pixels."""

    def __init__(self, width: int, height: int) -> None:
        from PIL import Image, ImageDraw

        self.size = (int(width), int(height))
        self.image = Image.new("RGB", (self.size[0] * SCALE, self.size[1] * SCALE), "white")
        self.draw = ImageDraw.Draw(self.image)

    def text(self, xy: tuple[float, float], s: str, size: int = 13, fill=INK, anchor: str = "la") -> None:
        """`s` at `xy`, placed by pillow's `anchor` (la: left/ascender, mm: centred, rm: right/middle)."""
        self.draw.text((xy[0] * SCALE, xy[1] * SCALE), s, fill=fill, font=font(size * SCALE), anchor=anchor)

    def text_width(self, s: str, size: int = 13) -> float:
        return font(size * SCALE).getlength(s) / SCALE

    def fit_text(self, s: str, width: float, size: int = 13) -> str:
        """`s`, cut with "..." so that it is at most `width` output pixels wide."""
        if self.text_width(s, size) <= width:
            return s
        while s and self.text_width(s + "...", size) > width:
            s = s[:-1]
        return s + "..."

    def polyline(self, points: np.ndarray, fill, width: float = 1.5, dash: float = 0.0) -> None:
        """(N, 2) output pixel coordinates -> a line through them (dashed every `dash` pixels)."""
        pts = np.asarray(points, float) * SCALE
        if len(pts) == 1:
            r = width * SCALE
            self.draw.ellipse([pts[0, 0] - r, pts[0, 1] - r, pts[0, 0] + r, pts[0, 1] + r], fill=fill)
            return
        if dash <= 0:
            self.draw.line([tuple(p) for p in pts], fill=fill, width=max(1, round(width * SCALE)), joint="curve")
            return
        for a, b in zip(pts[:-1], pts[1:]):  # dashes along each segment (markers are straight lines)
            n = max(1, int(np.linalg.norm(b - a) / (dash * SCALE)))
            for k in range(0, n, 2):
                self.draw.line([tuple(a + (b - a) * k / n), tuple(a + (b - a) * min(k + 1, n) / n)], fill=fill,
                               width=max(1, round(width * SCALE)))

    def rectangle(self, box: tuple[float, float, float, float], fill=None, outline=None) -> None:
        self.draw.rectangle([v * SCALE for v in box], fill=fill, outline=outline, width=SCALE)

    def paste(self, rgb: np.ndarray, box: tuple[int, int, int, int]) -> None:
        """(h, w, 3) uint8 -> fitted into `box` (output pixels), aspect kept, centred; pixel art
        stays sharp (nearest-neighbour when enlarged)."""
        from PIL import Image

        x0, y0, x1, y1 = (v * SCALE for v in box)
        h, w = rgb.shape[:2]
        k = min((x1 - x0) / w, (y1 - y0) / h)
        size = (max(1, round(w * k)), max(1, round(h * k)))
        picture = Image.fromarray(np.ascontiguousarray(rgb[..., :3])).resize(
            size, Image.NEAREST if k >= 1 else Image.LANCZOS)
        self.image.paste(picture, (round((x0 + x1 - size[0]) / 2), round((y0 + y1 - size[1]) / 2)))

    def axes(self, axes: Axes, y_label: str, x_label: str | None = None) -> None:
        """The frame of `axes`, its grid and tick labels on both axes, and the axis labels."""
        x0, y0, x1, y1 = axes.box
        lo, hi = axes.y_range
        for v in log_ticks(lo, hi) if axes.log_y else nice_ticks(lo, hi, 5):
            y = float(axes.to_pixels(np.array([axes.x_range[0]]), np.array([v]))[0, 1])
            self.polyline(np.array([[x0, y], [x1, y]]), GRID, 1)
            self.text((x0 - 6, y), tick_label(v), 11, anchor="rm")
        for v in nice_ticks(*axes.x_range, 8):
            x = float(axes.to_pixels(np.array([v]), np.array([hi]))[0, 0])
            self.polyline(np.array([[x, y0], [x, y1]]), GRID, 1)
            self.text((x, y1 + 6), tick_label(v), 11, anchor="ma")
        self.rectangle((x0, y0, x1, y1), outline=FRAME)
        self.text((x0, y0 - 6), y_label, 12, anchor="ld")
        if x_label:
            self.text(((x0 + x1) / 2, y1 + 24), x_label, 12, anchor="ma")

    def finish(self) -> np.ndarray:
        """-> (height, width, 3) uint8, downsampled from the drawing scale."""
        from PIL import Image

        return np.asarray(self.image.resize(self.size, Image.LANCZOS), dtype=np.uint8)
