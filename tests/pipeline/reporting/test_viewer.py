"""The forecast viewer (pipeline/reporting/viewer.py): its geometry, its page, and the page in headless Chromium with the
network shut (tests/browser.py): it draws the forecast scene and asks for nothing outside the file."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from fr3d_core import rigid
from pipeline.reporting import viewer as V
from tests.browser import OfflineBrowser, canvas_stats, find_chromium


def _scene(n_points: int = 3000, horizons: int = 2) -> V.Scene:
    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0, 111.5], [0, 100.0, 71.5], [0, 0, 1]])
    cloud = lambda name: V.Cloud(name, rng.uniform([-10, -2, 2], [10, 2, 30], (n_points, 3)))  # noqa: E731
    cams = np.stack([rigid.make(np.eye(3), [0, 0, 0.5 * k]) for k in range(1, 2 * horizons + 1)])
    views = [V.HorizonView(f"{0.5 * (i + 1):g}s", 2 * (i + 1), 0.5 * (i + 1), [cloud(f"forecast {i}")],
                           [("depth", np.full((144, 224, 3), 40 * i, np.uint8))]) for i in range(horizons)]
    ctx = cloud("context")
    ctx.rgb = rng.integers(0, 255, (n_points, 3), dtype=np.uint8)
    return V.Scene("test scene", ["a line"], K, (144, 224), ctx, np.stack([rigid.make(np.eye(3), [0, 0, -1.0]),
                                                                           np.eye(4)]), cams, views)


def test_a_frustum_reaches_the_image_corners_at_its_depth():
    K = np.array([[200.0, 0, 111.5], [0, 180.0, 71.5], [0, 0, 1]])
    c2w = rigid.make(rigid.rot_y(0.3) @ rigid.rot_x(-0.1), [1.0, -0.5, 4.0])
    seg = V.frustum_segments(c2w, K, (144, 224), depth=2.0)
    assert seg.shape == (8, 2, 3)
    np.testing.assert_allclose(seg[:4, 0], np.tile(c2w[:3, 3], (4, 1)))  # four edges from the camera centre
    corners = rigid.apply(rigid.invert(c2w), seg[:4, 1])
    np.testing.assert_allclose(corners[:, 2], 2.0)
    uv = (K @ corners.T).T[:, :2] / 2.0
    np.testing.assert_allclose(uv, [[-0.5, -0.5], [223.5, -0.5], [223.5, 143.5], [-0.5, 143.5]], atol=1e-9)
    np.testing.assert_allclose(seg[4:, 0], seg[:4, 1])  # then the rectangle through the corners
    np.testing.assert_allclose(seg[4:, 1], np.roll(seg[:4, 1], -1, axis=0))


def test_the_page_holds_the_scene_and_nothing_it_would_fetch():
    scene = _scene(n_points=30_000)
    page = V.render_page(scene)
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=[\"'](?!data:)", page)  # only inline / data: URIs
    fig = json.loads(re.search(r'id="fr3d-figure">(.*?)</script>', page, re.S)[1].replace("<\\/", "</"))
    by_name = {t["name"]: t for t in fig["data"]}
    ctx = by_name["context"]
    xs = np.frombuffer(base64.b64decode(ctx["x"]["bdata"]), "<f4")
    assert len(xs) == V.MAX_POINTS  # thinned for the page
    keep = np.linspace(0, 29_999, V.MAX_POINTS).round().astype(int)
    np.testing.assert_allclose(xs, scene.context.xyz[keep, 0], rtol=1e-6)  # x right
    zs = np.frombuffer(base64.b64decode(ctx["z"]["bdata"]), "<f4")
    np.testing.assert_allclose(zs, -scene.context.xyz[keep, 1], rtol=1e-6)  # up = -y of the camera
    assert ctx["marker"]["color"][0] == "#%02x%02x%02x" % tuple(scene.context.rgb[keep[0]])
    assert [by_name[f"forecast {i}"]["meta"]["horizon"] for i in (0, 1)] == [0, 1]
    # only the longest horizon's cloud shows at first (the slider starts there), the context always
    assert by_name["forecast 0"]["visible"] is False and by_name["forecast 1"]["visible"] is True
    path = by_name["forecast path"]
    assert len(path["x"]) == len(scene.forecast_cameras) + 1 and path["y"][0] == 0  # from the last context camera


def _box(b: OfflineBrowser) -> dict:
    return b.evaluate("(() => { const r = document.querySelector('#scene canvas').getBoundingClientRect();"
                      " return {x: r.x, y: r.y, width: r.width, height: r.height}; })()")


@pytest.mark.slow
def test_the_forecast_page_renders_offline_in_headless_chromium(shipped_forecasts, tmp_path):
    if find_chromium() is None:
        pytest.skip("no chromium on PATH: install Debian's chromium package (.ci/run does; see its log if it could not)")
    page = shipped_forecasts.folder_out / "forecast.html"
    empty = _scene(n_points=0)  # the same page with no points at all: what a blank canvas measures
    V.write_viewer(tmp_path / "empty.html", empty)
    with OfflineBrowser() as b:
        b.open(page.as_uri())
        b.wait_for("window.fr3dViewerReady === true")
        shot = b.screenshot()
        lit = canvas_stats(shot, _box(b))
        label = b.evaluate("document.getElementById('horizon-label').textContent")
        img = b.evaluate("document.querySelector('#horizon-images img').src")
        b.evaluate("(() => { const s = document.getElementById('horizon'); s.value = 0;"
                   " s.dispatchEvent(new Event('input')); return true; })()")
        b.wait_for("document.getElementById('scene').dataset.horizon === '0'")
        moved = np.abs(b.screenshot().astype(int) - shot.astype(int)).sum(2) > 30
        first = (b.evaluate("document.getElementById('horizon-label').textContent"),
                 b.evaluate("document.querySelector('#horizon-images img').src"))
        b.open((tmp_path / "empty.html").as_uri())
        b.wait_for("window.fr3dViewerReady === true")
        blank = canvas_stats(b.screenshot(), _box(b))
        leaks, asked = b.leaks(), list(b.requests)
        # the watch itself: a page that does reach out is caught (and its requests fail)
        (tmp_path / "remote.html").write_text('<img src="http://example.invalid/a.png"><script>'
                                              'fetch("https://example.invalid/b.json").catch(() => {});</script>')
        b.open((tmp_path / "remote.html").as_uri())
        b.wait_for("performance.getEntriesByType('resource').length >= 1", timeout=30)
        caught = b.leaks()
    assert caught == ["http://example.invalid/a.png", "https://example.invalid/b.json"], caught
    assert leaks == [], leaks  # nothing but the file itself and its data: URIs
    assert asked[0] == page.as_uri() and all(u.startswith(("file:", "data:")) for u in asked)
    # the forecast's clouds fill the canvas in thousands of colours (the context's RGB); the page without points
    # draws its grid, paths and frusta alone (4 % of the canvas, 850 colours here on 2026-12-24; 15 % and 15,700)
    assert lit["foreground"] > 0.05 and lit["colours"] > 2000, lit
    assert lit["foreground"] > 2 * blank["foreground"] and lit["colours"] > 5 * blank["colours"], (lit, blank)
    # the slider picks the horizon: its label and depth picture change, and so does the scene
    assert label.startswith("t+2s") and first[0].startswith("t+0.2s") and first[1] != img
    assert first[1].startswith("data:image/png;base64,") and moved.mean() > 0.01
