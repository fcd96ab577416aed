"""envs/video.py: GIF/MP4/PNG export, contact sheets, camera tiles and the bitmap font."""

import os

import imageio.v3 as iio
import numpy as np
import pytest

from tempofit_jax.envs import video


def _clip(t=5, h=12, w=16, seed=0):
    """Frames with few distinct colours (GIF-exact), no two consecutive frames equal."""
    rng = np.random.default_rng(seed)
    f = (rng.integers(0, 4, (t, h, w, 3)) * 85).astype(np.uint8)
    f[:, 0, 0] = np.arange(t)[:, None] * 40          # make every frame distinct
    return f


def _gif_frames(path):
    """All GIF frames, each repeated by its duration / the shortest duration."""
    frames = iio.imread(path, index=None)[..., :3]
    durs = [iio.immeta(path, index=i)["duration"] for i in range(len(frames))]
    unit = min(durs)
    return np.concatenate([np.repeat(f[None], int(round(d / unit)), 0)
                           for f, d in zip(frames, durs)]), unit


def test_gif_round_trip(tmp_path):
    f = _clip()
    p = video.save_gif(f, tmp_path / "a.gif", fps=20)
    back, unit = _gif_frames(p)
    np.testing.assert_array_equal(back, f)
    assert unit == 50
    assert iio.immeta(p)["loop"] == 0
    assert os.listdir(tmp_path) == ["a.gif"]            # no temp file left behind


def test_gif_repeated_frames_keep_timing(tmp_path):
    f = _clip(3)
    f = np.concatenate([f[:1], f[:1], f[1:], f[2:], f[2:]])   # 6 frames with repeats
    back, unit = _gif_frames(video.save_gif(f, tmp_path / "r.gif", fps=10))
    assert unit == 100
    np.testing.assert_array_equal(back, f)


def test_write_is_atomic_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "keep.gif"
    video.save_gif(_clip(2), p, fps=5)
    before = p.read_bytes()

    def broken(path, *a, **k):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(iio, "imwrite", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        video.save_gif(_clip(3, seed=1), p, fps=5)
    assert p.read_bytes() == before
    assert os.listdir(tmp_path) == ["keep.gif"]


def test_frame_validation(tmp_path):
    with pytest.raises(ValueError, match=r"frames must be uint8 \[T,H,W,3\], got dtype float32"):
        video.save_gif(np.zeros((2, 4, 4, 3), np.float32), tmp_path / "x.gif")
    with pytest.raises(ValueError, match=r"frames must have shape \[T,H,W,3\].*\(4, 4, 3\)"):
        video.save_gif(np.zeros((4, 4, 3), np.uint8), tmp_path / "x.gif")
    with pytest.raises(ValueError, match="fps"):
        video.save_gif(_clip(2), tmp_path / "x.gif", fps=0)
    with pytest.raises(ValueError, match=r"must end in \.gif"):
        video.save_gif(_clip(2), tmp_path / "x.png")
    with pytest.raises(ValueError, match="H and W must be even"):
        video.save_mp4(_clip(2, h=5), tmp_path / "x.mp4")
    assert os.listdir(tmp_path) == []


def test_mp4_or_clear_import_error(tmp_path):
    f = _clip(4, h=16, w=16)
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="imageio-ffmpeg"):
            video.save_mp4(f, tmp_path / "a.mp4")
        assert os.listdir(tmp_path) == []
        return
    p = video.save_mp4(f, tmp_path / "a.mp4", fps=10)
    back = iio.imread(p, index=None)
    assert back.shape == f.shape                       # lossy codec: count and size only


def test_contact_sheet_layout(tmp_path):
    f = _clip(5, 6, 7)
    sheet = video.contact_sheet(f, 2, tmp_path / "s.png", pad=1, pad_value=200)
    assert sheet.shape == (3 * 7 + 1, 2 * 8 + 1, 3)
    for i in range(5):
        r, c = i // 2, i % 2
        np.testing.assert_array_equal(sheet[1 + 7 * r:7 + 7 * r, 1 + 8 * c:8 + 8 * c], f[i])
    assert np.all(sheet[15:21, 9:16] == 200)           # the empty sixth cell
    assert np.all(sheet[0] == 200) and np.all(sheet[:, 8] == 200)
    np.testing.assert_array_equal(iio.imread(tmp_path / "s.png")[..., :3], sheet)
    with pytest.raises(ValueError, match="cols must be a positive int"):
        video.contact_sheet(f, 0)
    with pytest.raises(ValueError, match="one entry per frame"):
        video.contact_sheet(f, 2, labels=["a"])


def test_contact_sheet_labels_touch_only_the_corner():
    f = np.zeros((2, 12, 20, 3), np.uint8)
    sheet = video.contact_sheet(f, 2, pad=0, labels=["T1", "T2"])
    ink = np.argwhere(sheet.any(-1))
    th, tw = video.text_size("T1")
    assert ink[:, 0].min() >= 1 and ink[:, 0].max() < 1 + th
    left = ink[ink[:, 1] < 20]
    assert left[:, 1].min() >= 1 and left[:, 1].max() < 1 + tw
    assert not np.array_equal(sheet[:, :20], sheet[:, 20:])   # different labels


def test_tile_cameras():
    cams = _clip(3, 8, 10)
    out = video.tile_cameras(cams, pad=2, pad_value=7)
    assert out.shape == (8, 3 * 10 + 2 * 2, 3)
    for i in range(3):
        np.testing.assert_array_equal(out[:, 12 * i:12 * i + 10], cams[i])
    assert np.all(out[:, 10:12] == 7)
    named = video.tile_cameras({"base": cams[0], "wrist": cams[1]})
    np.testing.assert_array_equal(named, np.concatenate([cams[0], cams[1]], axis=1))
    clip = np.stack([cams, cams[::-1]])                       # [T=2, n_cams=3, H, W, 3]
    tiled = video.tile_cameras(clip, "EP 3")
    band = 5 + 2
    assert tiled.shape == (2, band + 8, 30, 3)
    np.testing.assert_array_equal(tiled[1, band:], video.tile_cameras(cams[::-1]))
    assert tiled[0, :band].any() and not tiled[0, :band, 20:].any()   # text at the left


# Independent transcriptions of three glyphs of the 3x5 font.
_EXPECTED = {
    "T": ["###",
          ".#.",
          ".#.",
          ".#.",
          ".#."],
    "4": ["#.#",
          "#.#",
          "###",
          "..#",
          "..#"],
    "%": ["#.#",
          "..#",
          ".#.",
          "#..",
          "#.#"],
}


@pytest.mark.parametrize("ch", sorted(_EXPECTED))
def test_draw_text_glyph_bitmap(ch):
    img = video.draw_text(np.zeros((7, 5, 3), np.uint8), ch, (1, 1), color=(255, 0, 9))
    want = np.array([[c == "#" for c in row] for row in _EXPECTED[ch]])
    ink = img[1:6, 1:4]
    np.testing.assert_array_equal(ink[..., 0] == 255, want)
    assert np.all(ink[want] == [255, 0, 9])
    mask = np.zeros((7, 5), bool)
    mask[1:6, 1:4] = want
    assert not img[~mask].any()                        # nothing drawn outside the glyph


def test_draw_text_scale_size_and_errors():
    img = np.zeros((20, 40, 3), np.uint8)
    out = video.draw_text(img, "t4", (2, 3), scale=2)
    assert video.text_size("t4", 2) == (10, 14)
    small = video.draw_text(np.zeros((5, 7, 3), np.uint8), "T4", (0, 0))
    np.testing.assert_array_equal(out[3:13, 2:16], np.kron(small, np.ones((2, 2, 1), np.uint8)))
    assert not img.any()                               # input untouched
    with pytest.raises(ValueError, match="character '@' is not in the built-in font"):
        video.draw_text(img, "a@b")
    with pytest.raises(ValueError, match="does not fit"):
        video.draw_text(img, "TOO LONG A LABEL")


def test_the_gif_episode_prefers_the_one_the_memory_chose_right():
    """first_disagreement: the first episode a fails and b solves; with decisions recorded, the
    first of those where b chose right and a wrong comes first; length mismatches are refused."""
    import pytest

    from tempofit_jax.eval.gif import first_disagreement

    a, b = (True, False, False, False, False), (True, True, False, True, True)
    assert first_disagreement(a, b) == 1
    assert first_disagreement(a, a) is None
    # episode 1: both chose wrong first (b recovered); episode 3: b right, a wrong -> shown
    assert first_disagreement(a, b, (1, -1, 0, -1, -1), (1, -1, 0, 1, 1)) == 3
    assert first_disagreement(a, b, (1, -1, 0, 0, 0), (1, -1, 0, 1, 1)) == 1  # no such pair: the first win
    assert first_disagreement(a, b, (), (1, -1, 0, 1, 1)) == 1  # one side unrecorded: success only
    with pytest.raises(ValueError, match="b_success has 4 episodes, a_success 5"):
        first_disagreement(a, b[:4])
    with pytest.raises(ValueError, match="a_decision has 2 episodes"):
        first_disagreement(a, b, (1, 1), (1, -1, 0, 1, 1))
