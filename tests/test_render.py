"""atomlib.render (the pure frame maker) and the env's render_mode="rgb_array"."""

import numpy as np
import pytest

from atomlib.env import RENDER_UPSCALE, AtomManipulationEnv
from atomlib.render import ADATOM_RGB, TARGET_RGB, height_rgb, scan_frame_rgb


def _pixel(frame, xy_nm, origin_nm, size_nm):
    """The frame's pixel (row, column) at a position, nm (row 0 at the top: +y up)."""
    n = frame.shape[0]
    col = int((xy_nm[0] - origin_nm[0]) / size_nm * n)
    row = n - 1 - int((xy_nm[1] - origin_nm[1]) / size_nm * n)
    return tuple(frame[row, col])


def test_frame_is_plus_y_up_and_markers_sit_where_they_belong():
    img = np.repeat(np.linspace(0, 1, 16)[:, None], 16, axis=1)  # row 0 (low y) lowest, row 15 highest
    f = scan_frame_rgb(img, (0.0, 0.0), 4.0, 16, upscale=2)
    assert f.shape == (32, 32, 3) and f.dtype == np.uint8
    assert tuple(f[0, 0]) == (255, 255, 255) and tuple(f[-1, 0]) == (0, 0, 0)  # high y at the top
    f = scan_frame_rgb(None, (0.0, 0.0), 4.0, 16, adatom_nm=(1.0, 3.0), target_nm=(3.0, 1.0),
                       threshold_nm=0.5, upscale=4)
    assert _pixel(f, (1.0, 3.0), (0, 0), 4.0) == ADATOM_RGB
    assert _pixel(f, (3.0, 1.0), (0, 0), 4.0) == TARGET_RGB
    assert _pixel(f, (3.5, 1.0), (0, 0), 4.0) == TARGET_RGB  # on the success circle
    assert _pixel(f, (3.25, 1.0), (0, 0), 4.0) == (0, 0, 0)  # inside it, the background
    # a marker outside the frame is simply not drawn
    assert not scan_frame_rgb(None, (0.0, 0.0), 4.0, 16, adatom_nm=(9.0, 9.0)).any()


def test_height_colours_are_afmhot_like_and_robust():
    rgb = height_rgb(np.linspace(0, 1, 100).reshape(10, 10))
    assert tuple(rgb[0, 0]) == (0, 0, 0) and tuple(rgb[-1, -1]) == (255, 255, 255)
    assert not height_rgb(np.full((4, 4), 3.0)).any()  # flat: black
    assert not height_rgb(np.full((4, 4), np.nan)).any()


@pytest.mark.parametrize("kw,match", [({"pixels": 0}, "pixels"), ({"upscale": 1.5}, "upscale"),
                                      ({"size_nm": -1.0}, "size_nm"), ({"pixels": 8}, r"shape \(8, 8\)")])
def test_bad_frame_arguments_raise(kw, match):
    args = {"image_nm": np.zeros((16, 16)), "origin_nm": (0, 0), "size_nm": 4.0, "pixels": 16, **kw}
    with pytest.raises(ValueError, match=match):
        scan_frame_rgb(**args)


def test_env_renders_the_current_scan_with_adatom_and_goal():
    env = AtomManipulationEnv(tip="tip1", sim_seed=0, render_mode="rgb_array")
    _, info = env.reset(seed=0)
    frame = env.render()
    n = RENDER_UPSCALE * env.scan_pixels
    assert frame.shape == (n, n, 3) and frame.dtype == np.uint8
    origin = env.initial_frame_nm - env.scan_size_nm / 2  # the first scan's frame
    assert _pixel(frame, info["adatom_nm"], origin, env.scan_size_nm) == ADATOM_RGB
    assert _pixel(frame, info["target_nm"], origin, env.scan_size_nm) == TARGET_RGB
    before = frame.copy()
    env.step(env.physical_to_action((0, 0), (0.8, 0.0), 10.0, 6.0))
    assert not np.array_equal(env.render(), before)  # a new scan, the adatom moved


def test_env_render_in_fast_mode_and_without_a_render_mode():
    env = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert (frame == ADATOM_RGB).all(axis=-1).any() and (frame == TARGET_RGB).all(axis=-1).any()
    plain = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True)
    plain.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert plain.render() is None
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        AtomManipulationEnv(tip="tip1", sim_seed=0, render_mode="human")
