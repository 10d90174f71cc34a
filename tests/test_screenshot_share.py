"""tools/screenshot_recording.py without a browser: the 3D panel's non-grid share and the tab
bar's titles, on synthetic pictures drawn like Rerun 0.41's web viewer."""

import os
import sys

import numpy as np
import pytest

from .helpers import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import screenshot_recording as shots  # noqa: E402


def viewer(h=400, w=600, box=(200, 100, 500, 380), grid_every=20):
    """A white UI with a left-panel border at x = 99, a 3D panel in `box` of the scene's
    background with antialiased grid lines (alpha 110 and half of it) every `grid_every` px
    (none on the panel's edge)."""
    img = np.full((h, w, 3), 255, np.uint8)
    img[:, 99] = 223
    x0, y0, x1, y1 = box
    bg = np.asarray(shots.SCENE_BACKGROUND, np.float64)
    grid = np.asarray(shots.GRID_COLOR, np.float64)
    panel = np.tile(bg, (y1 - y0, x1 - x0, 1))
    for alpha, offset in ((110 / 255, 0), (55 / 255, 1)):  # a line and its antialiased edge
        line = np.round(alpha * grid + (1 - alpha) * bg)
        panel[grid_every // 2 + offset::grid_every, :] = line
        panel[:, grid_every // 2 + offset::grid_every] = line
    img[y0:y1, x0:x1] = panel.astype(np.uint8)
    return img


def test_an_empty_grid_has_share_zero_and_its_box_is_the_panel():
    s = shots.panel_share(viewer())
    assert s.box == (200, 100, 500, 380)
    assert s.share == 0.0


def test_a_drawn_body_counts_its_pixels_whatever_its_colour():
    img = viewer()
    img[150:200, 250:310] = (178, 127, 76)  # walker's "self" material
    img[300:310, 400:420] = (40, 40, 40)  # dark, but off the background-grid line
    s = shots.panel_share(img)
    assert s.share == pytest.approx((50 * 60 + 10 * 20) / (300 * 280))


def test_text_and_the_camera_outside_the_panel_do_not_count():
    img = viewer()
    img[10:30, 120:190] = (30, 30, 30)  # a title
    img[50:90, 520:590] = (0, 200, 0)  # another panel's image
    assert shots.panel_share(img).share == 0.0


def test_no_panel_of_the_scene_background():
    img = np.full((200, 300, 3), 255, np.uint8)
    assert shots.panel_share(img).box is None


def test_tab_titles_are_the_runs_of_ink_in_the_first_band_right_of_the_border():
    img = viewer()
    img[40:52, 20:60] = 30  # the left panel's own text, left of the border
    for x0, x1 in ((110, 150), (170, 230), (250, 290)):
        img[44:56, x0:x0 + 8] = 60  # icon
        img[44:56, x0 + 12:x1] = 40  # name (letters closer than `gap`)
    img[70:80, 110:400] = 30  # the views' titles below the tab bar
    assert shots.tab_titles(img) == [(129, 50), (199, 50), (269, 50)]


def test_the_task_table_rows_come_from_the_summaries(tmp_path, capsys):
    """tools/screenshot_table.py: one row per task in the README's order, a task's last line
    winning, the tab times read from its shot.log."""
    import screenshot_table

    for out, lines in (("a", ["walker\tc1\t0.0100\tok\t10\t20", "walker\tc2\t0.0032\tok\t0\t9"]),
                       ("b", ["gym-hopper\tc1\tnone\terror 2\t5\t6"])):
        for line in lines:
            task = line.split("\t")[0]
            os.makedirs(tmp_path / out / task, exist_ok=True)
            (tmp_path / out / task / "shot.log").write_text(
                "x/training.png: Training: no 3D panel; 7 s\n"
                "x/evaluation.png: Evaluation: 3D panel ...: 0.0032 non-grid (ok); 8 s\n")
        (tmp_path / out / "summary.tsv").write_text("\n".join(lines) + "\n")
    assert screenshot_table.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows == [
        "| walker (`configs/walker.py`) | c2 | 0.0032 | ok | 0 s | 7 s | 8 s | "
        "[Training](walker-training.png), [Evaluation](walker-evaluation.png) |",
        "| gym-hopper (`configs/gym/hopper.py`) | c1 | none | error 2 | 5 s | 7 s | 8 s | "
        "[Training](gym-hopper-training.png), [Evaluation](gym-hopper-evaluation.png) |"]
