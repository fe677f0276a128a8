"""Video frames: the achieved and the recorded hand side by side, with their labels
and the activation colour bar (`compose_frame`), and the files they go to (`writer_for`:
an H.264 video, an animated GIF with one palette, or one PNG still)."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from e2t.errors import RenderError

BACKDROP = (0.13, 0.14, 0.17)


def activation_rgb(a: np.ndarray) -> np.ndarray:
    """(..., ) activations in [0, 1] -> (..., 3) RGB in [0, 1]: slate grey (at rest)
    through orange to red (fully active), on the square root of the activation so the
    small activations of a relaxed hand still show."""
    stops = np.array([[0.52, 0.58, 0.68], [0.99, 0.62, 0.16], [0.93, 0.09, 0.07]])
    s = np.sqrt(np.clip(np.nan_to_num(np.asarray(a, dtype=np.float64)), 0.0, 1.0)) * 2.0
    i = np.minimum(s.astype(int), 1)
    f = (s - i)[..., None]
    return stops[i] * (1.0 - f) + stops[i + 1] * f

# ---------------------------------------------------------------------------
# frames: the two hands side by side, with labels


@functools.lru_cache(maxsize=8)
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the bitmap font
        return ImageFont.load_default()


def _colorbar(width: int, height: int) -> np.ndarray:
    x = np.linspace(0.0, 1.0, width)
    row = (activation_rgb(x) * 255).astype(np.uint8)
    return np.repeat(row[None], height, axis=0)


def compose_frame(achieved: np.ndarray, reference: np.ndarray | None, *, t: float | None = None, achieved_ok: bool = True, reference_ok: bool = True, title: str | None = None, error_deg: float | None = None) -> np.ndarray:
    """One video frame: the achieved image (and the reference image beside it), labelled;
    a panel whose pose is missing is dimmed and says why."""
    from PIL import Image, ImageDraw

    h, w = achieved.shape[:2]
    size = max(10, h // 16)
    font, small = _font(size), _font(max(9, int(size * 0.8)))
    panels = [np.asarray(achieved, dtype=np.uint8)]
    if reference is not None:
        panels.append(np.asarray(reference, dtype=np.uint8))
    oks = [achieved_ok, reference_ok][: len(panels)]
    out = []
    for i, (p, ok) in enumerate(zip(panels, oks)):
        if not ok:
            p = (p.astype(np.float32) * 0.35).astype(np.uint8)
        if i == 0:  # activation colour bar, bottom right
            bw, bh = max(30, w // 5), max(4, h // 40)
            y0, x0 = h - bh - max(5, h // 30), w - bw - 16
            p = p.copy()
            p[y0 : y0 + bh, x0 : x0 + bw] = _colorbar(bw, bh)
        im = Image.fromarray(p)
        dr = ImageDraw.Draw(im)

        def text(xy, msg, fnt, fill=(235, 235, 235), anchor="la"):
            # on a patch of the backdrop's colour, so it reads over bones and muscles too
            x0_, y0_, x1_, y1_ = dr.textbbox(xy, msg, font=fnt, anchor=anchor)
            dr.rectangle((x0_ - 2, y0_ - 1, x1_ + 2, y1_ + 1), fill=tuple(int(c * 255 * (0.35 if not ok else 1)) for c in BACKDROP))
            dr.text(xy, msg, fill=fill, font=fnt, anchor=anchor)

        text((6, 4), "MyoHand: achieved" if i == 0 else "recorded: reference", font)
        if i == 0:
            text((x0 - 4, y0 + bh / 2), "activation 0", small, (200, 200, 200), "rm")
            text((x0 + bw + 4, y0 + bh / 2), "1", small, (200, 200, 200), "lm")
            if title:
                text((6, 7 + size), title, small, (170, 170, 170))
        if not ok:
            text((6, h // 2), "not simulated (IK failure)" if i == 0 else "IK failure: no pose", font, (255, 200, 80), "lm")
        if i == len(panels) - 1 and t is not None:
            text((6, h - 5), f"t = {t:6.2f} s", font, anchor="lb")
        if i == 1 and error_deg is not None and ok and oks[0]:
            text((w - 6, h - 5), f"mean error {error_deg:.2g}\u00b0", small, (200, 200, 200), "rb")
        out.append(np.asarray(im))
    if len(out) == 2:
        sep = np.full((h, 2, 3), 60, dtype=np.uint8)
        return np.concatenate([out[0], sep, out[1]], axis=1)
    return out[0]


# ---------------------------------------------------------------------------
# writers


class GifWriter:
    """One palette for every frame (the first frame's 255 colours): a still part of the
    picture keeps its pixels from frame to frame, and the file stays small."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps, self.frames, self.palette = path, fps, [], None

    def add(self, frame: np.ndarray) -> None:
        from PIL import Image

        im = Image.fromarray(frame)
        if self.palette is None:
            self.palette = im.quantize(colors=255, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        self.frames.append(im.quantize(palette=self.palette, dither=Image.Dither.NONE))

    def close(self) -> None:
        if not self.frames:
            return
        duration = max(20, int(round(100.0 / self.fps)) * 10)  # GIF counts in 1/100 s
        first, *rest = self.frames
        first.save(self.path, format="GIF", save_all=True, append_images=rest, duration=duration, loop=0, optimize=False, disposal=1)


class Mp4Writer:
    def __init__(self, path: Path, fps: float, width: int, height: int):
        try:
            import imageio_ffmpeg
        except ImportError:
            raise RenderError(str(path), "writing .mp4 needs imageio-ffmpeg (pip install 'e2t[plot]'); or write a .gif") from None
        self.size = (width + width % 2, height + height % 2)  # H.264 in yuv420p wants even sides
        self.gen = imageio_ffmpeg.write_frames(
            str(path), self.size, fps=fps, quality=7, macro_block_size=1, ffmpeg_log_level="error", output_params=["-movflags", "+faststart"]
        )
        self.gen.send(None)

    def add(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        if (w, h) != self.size:
            frame = np.pad(frame, ((0, self.size[1] - h), (0, self.size[0] - w), (0, 0)), mode="edge")
        self.gen.send(np.ascontiguousarray(frame))

    def close(self) -> None:
        self.gen.close()


class PngWriter:
    def __init__(self, path: Path):
        self.path, self.frame = path, None

    def add(self, frame: np.ndarray) -> None:
        if self.frame is None:
            self.frame = frame

    def close(self) -> None:
        from PIL import Image

        if self.frame is not None:
            Image.fromarray(self.frame).save(self.path, format="PNG", optimize=True)


def writer_for(path: Path, fps: float, width: int, height: int):
    kind = path.suffix.lower()
    if kind == ".gif":
        return GifWriter(path, fps)
    if kind == ".mp4":
        return Mp4Writer(path, fps, width, height)
    if kind == ".png":
        return PngWriter(path)
    raise RenderError(str(path), f"unknown output kind {path.suffix or '(no suffix)'!r}: use .mp4, .gif or .png")
