"""Export rendered rollouts: GIF / MP4 (imageio), contact sheets and labelled camera tiles.

Frames are uint8 RGB: a clip is `[T, H, W, 3]`, one time step of several cameras is
`[n_cams, H, W, 3]` (what `render.make_renderer` returns). Every file is written atomically
(`tempofit_jax.convert.atomic.atomic_path`: a temporary file beside the target, then a rename). Text labels use a built-in
3x5 bitmap font (upper-case letters, digits, common punctuation), so no font dependency.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from tempofit_jax.convert.atomic import atomic_path

__all__ = ["save_gif", "save_mp4", "save_png", "contact_sheet", "tile_cameras", "draw_text",
           "text_size"]


# ------------------------------------------------------------------------------ checks / io
def _check_frames(frames, name: str = "frames", ndim: int = 4) -> np.ndarray:
    """frames must be a uint8 array [..., H, W, 3] with `ndim` dims and no empty axis."""
    a = np.asarray(frames)
    want = "[T,H,W,3]" if ndim == 4 else "[H,W,3]"
    if a.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 {want}, got dtype {a.dtype}")
    if a.ndim != ndim or a.shape[-1] != 3 or 0 in a.shape:
        raise ValueError(f"{name} must have shape {want} (RGB, non-empty), got {a.shape}")
    return a


def _check_fps(fps) -> float:
    if not isinstance(fps, (int, float, np.integer, np.floating)) or not 0 < fps <= 1000:
        raise ValueError(f"fps must be a number in (0, 1000], got {fps!r}")
    return float(fps)


def _atomic_write(path, write: Callable[[str], None]) -> Path:
    """Call write(tmp_path) on a temp file next to `path` (same suffix), then rename."""
    with atomic_path(path, force=True) as tmp:
        write(str(tmp))
    return Path(path)


def save_gif(frames, path, fps: float = 10.0, *, loop: int = 0) -> Path:
    """Write uint8 [T,H,W,3] frames to an animated GIF (Pillow via imageio).

    GIF stores at most 256 colours per frame (Pillow quantizes richer frames) and the encoder
    merges identical consecutive frames into one with the summed duration; playback timing is
    unchanged. Durations are whole milliseconds (1000/fps rounded)."""
    import imageio.v3 as iio
    a = _check_frames(frames)
    ms = max(1, int(round(1000.0 / _check_fps(fps))))
    if Path(path).suffix.lower() != ".gif":
        raise ValueError(f"save_gif: path must end in .gif, got {str(path)!r}")
    return _atomic_write(path, lambda tmp: iio.imwrite(tmp, a, extension=".gif", duration=ms,
                                                       loop=int(loop)))


def save_mp4(frames, path, fps: float = 10.0, *, quality: int = 8) -> Path:
    """Write uint8 [T,H,W,3] frames to an H.264 MP4 (yuv420p; H and W must be even).

    Needs the `imageio-ffmpeg` package (ImportError naming it if missing)."""
    a = _check_frames(frames)
    fps = _check_fps(fps)
    if a.shape[1] % 2 or a.shape[2] % 2:
        raise ValueError(f"save_mp4: H and W must be even for yuv420p H.264, got frames of "
                         f"shape {a.shape}")
    if Path(path).suffix.lower() != ".mp4":
        raise ValueError(f"save_mp4: path must end in .mp4, got {str(path)!r}")
    try:
        import imageio_ffmpeg  # noqa: F401  (the backend imageio's FFMPEG plugin needs)
    except ImportError as e:
        raise ImportError("save_mp4 needs the `imageio-ffmpeg` package (pip install "
                          "imageio-ffmpeg); use save_gif instead") from e
    import imageio.v2 as iio2

    def write(tmp):
        w = iio2.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                            quality=quality, pixelformat="yuv420p", macro_block_size=2)
        try:
            for f in a:
                w.append_data(f)
        finally:
            w.close()

    return _atomic_write(path, write)


def save_png(image, path) -> Path:
    """Write one uint8 [H,W,3] image to a PNG file."""
    import imageio.v3 as iio
    a = _check_frames(image, "image", ndim=3)
    return _atomic_write(path, lambda tmp: iio.imwrite(tmp, a, extension=".png"))


# ------------------------------------------------------------------------------ bitmap text
# 3x5 glyphs, rows top to bottom, '1' = ink.
_GLYPHS = {
    "A": "010101111101101", "B": "110101110101110", "C": "011100100100011",
    "D": "110101101101110", "E": "111100110100111", "F": "111100110100100",
    "G": "011100101101011", "H": "101101111101101", "I": "111010010010111",
    "J": "001001001101010", "K": "101101110101101", "L": "100100100100111",
    "M": "101111111101101", "N": "110101101101101", "O": "010101101101010",
    "P": "110101110100100", "Q": "010101101110011", "R": "110101110101101",
    "S": "011100010001110", "T": "111010010010010", "U": "101101101101111",
    "V": "101101101101010", "W": "101101111111101", "X": "101101010101101",
    "Y": "101101010010010", "Z": "111001010100111",
    "0": "111101101101111", "1": "010110010010111", "2": "110001010100111",
    "3": "110001010001110", "4": "101101111001001", "5": "111100110001110",
    "6": "011100111101111", "7": "111001010010010", "8": "111101111101111",
    "9": "111101111001110",
    " ": "000000000000000", ".": "000000000000010", ",": "000000000010100",
    ":": "000010000010000", "-": "000000111000000", "_": "000000000000111",
    "=": "000111000111000", "+": "000010111010000", "/": "001001010100100",
    "%": "101001010100101", "(": "010100100100010", ")": "010001001001010",
    "?": "110001010000010", "!": "010010010000010", "#": "101111101111101",
    "[": "110100100100110", "]": "011001001001011", "*": "000101010101000",
    "<": "001010100010001", ">": "100010001010100", "|": "010010010010010",
}
_GW, _GH = 3, 5


def text_size(text: str, scale: int = 1) -> tuple[int, int]:
    """(height, width) in pixels of `text` drawn by draw_text (1 px gap between glyphs)."""
    n = len(text)
    return _GH * scale, max(0, n * (_GW + 1) - 1) * scale


def _glyph(ch: str) -> np.ndarray:
    g = _GLYPHS.get(ch.upper())
    if g is None:
        raise ValueError(f"draw_text: character {ch!r} is not in the built-in font "
                         f"(supported: {''.join(sorted(_GLYPHS))!r}, letters case-insensitive)")
    return np.array([c == "1" for c in g], bool).reshape(_GH, _GW)


def draw_text(image, text: str, xy: tuple[int, int] = (1, 1), *, scale: int = 1,
              color=(255, 255, 255)) -> np.ndarray:
    """Return a copy of uint8 [H,W,3] `image` with `text` drawn, top-left corner at xy=(x, y).

    Ink that falls outside the image is an error (ValueError), not clipped."""
    img = _check_frames(image, "image", ndim=3).copy()
    if not isinstance(scale, (int, np.integer)) or scale < 1:
        raise ValueError(f"draw_text: scale must be a positive int, got {scale!r}")
    col = np.asarray(color)
    if col.shape != (3,) or col.min() < 0 or col.max() > 255:
        raise ValueError(f"draw_text: color must be 3 ints in [0,255], got {color!r}")
    th, tw = text_size(text, scale)
    x, y = int(xy[0]), int(xy[1])
    if x < 0 or y < 0 or y + th > img.shape[0] or x + tw > img.shape[1]:
        raise ValueError(f"draw_text: text {text!r} ({th}x{tw} px at x={x}, y={y}) does not fit "
                         f"an image of shape {img.shape}")
    for i, ch in enumerate(text):
        mask = np.kron(_glyph(ch), np.ones((scale, scale), bool))
        x0 = x + i * (_GW + 1) * scale
        img[y:y + th, x0:x0 + _GW * scale][mask] = col.astype(np.uint8)
    return img


# ------------------------------------------------------------------------- sheets and tiles
def contact_sheet(frames, cols: int, path=None, *, pad: int = 2, pad_value: int = 255,
                  labels: Sequence[str] | None = None, label_scale: int = 1) -> np.ndarray:
    """Tile uint8 [T,H,W,3] frames row-major into a grid of `cols` columns.

    Returns uint8 [rows*(H+pad)+pad, cols*(W+pad)+pad, 3] with rows = ceil(T/cols); empty
    cells and the gutters are `pad_value`. labels (one per frame, optional) are drawn in the
    top-left corner of each cell. Also written to `path` as PNG when given."""
    a = _check_frames(frames)
    if not isinstance(cols, (int, np.integer)) or cols < 1:
        raise ValueError(f"contact_sheet: cols must be a positive int, got {cols!r}")
    if not isinstance(pad, (int, np.integer)) or pad < 0 or not 0 <= pad_value <= 255:
        raise ValueError(f"contact_sheet: pad must be an int >= 0 and pad_value in [0,255], got "
                         f"pad={pad!r}, pad_value={pad_value!r}")
    if labels is not None and len(labels) != a.shape[0]:
        raise ValueError(f"contact_sheet: labels must have one entry per frame ({a.shape[0]}), "
                         f"got {len(labels)}")
    t, h, w, _ = a.shape
    rows = -(-t // cols)
    sheet = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), pad_value, np.uint8)
    for i in range(t):
        r, c = divmod(i, cols)
        cell = a[i] if labels is None else draw_text(a[i], labels[i], scale=label_scale)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        sheet[y:y + h, x:x + w] = cell
    if path is not None:
        save_png(sheet, path)
    return sheet


def tile_cameras(images, label: str | None = None, *, pad: int = 0, pad_value: int = 0,
                 label_scale: int = 1, label_height: int | None = None) -> np.ndarray:
    """Put several cameras side by side, with an optional text band on top.

    images: uint8 [n_cams,H,W,3] (one time step, what the renderer returns), [T,n_cams,H,W,3]
    (a clip: every frame is tiled) or a mapping camera -> [H,W,3] (insertion order).
    Returns uint8 [(band) + H, n_cams*W + (n_cams-1)*pad, 3], or with a leading T axis for a
    clip. The label band is `label_height` px (default 5*label_scale + 2), black, white text."""
    if isinstance(images, Mapping):
        images = np.stack([_check_frames(v, f"images[{k!r}]", ndim=3)
                           for k, v in images.items()])
    a = np.asarray(images)
    if a.ndim == 5:
        return np.stack([tile_cameras(f, label, pad=pad, pad_value=pad_value,
                                      label_scale=label_scale, label_height=label_height)
                         for f in _check_5d(a)])
    a = _check_frames(a, "images")
    n, h, w, _ = a.shape
    out = np.full((h, n * w + (n - 1) * pad, 3), pad_value, np.uint8)
    for i in range(n):
        out[:, i * (w + pad):i * (w + pad) + w] = a[i]
    if label is None:
        return out
    band_h = label_height if label_height is not None else _GH * label_scale + 2
    band = np.zeros((band_h, out.shape[1], 3), np.uint8)
    band = draw_text(band, label, (1, (band_h - _GH * label_scale) // 2), scale=label_scale)
    return np.concatenate([band, out], axis=0)


def _check_5d(a: np.ndarray) -> np.ndarray:
    if a.dtype != np.uint8 or a.shape[-1] != 3 or 0 in a.shape:
        raise ValueError(f"images must be uint8 [T,n_cams,H,W,3], got {a.dtype} {a.shape}")
    return a
