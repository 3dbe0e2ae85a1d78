"""A forecast as one self-contained HTML page: its 3D scene, camera path and depth, viewed offline in a browser.

The page (``forecast.html`` of ``fr3d forecast``, ``fr3d export --html`` and the evaluation's pictured window)
holds everything it shows: plotly.js (the bundle of the installed ``plotly`` package, embedded, MIT), the point
clouds as base64 float32 arrays, the depth pictures as PNG data URIs. No script, font, style or image is fetched,
so it opens from the file system with the network off (tests/pipeline/reporting/test_viewer.py loads it in headless
Chromium and checks that no request is made).

What it draws, in the last context camera (OpenCV x right, y down, z forward; shown with up = -y):

- the context point cloud (the teacher's of the last context frame, in its RGB colours);
- one forecast point cloud per horizon, each in its horizon's colour, the horizon picked with a slider (or all);
- the camera paths (context, forecast, and the Oracle's where known) with a frustum per camera, the one of the
  picked horizon drawn thicker;
- beside it, the depth pictures of the picked horizon (and the context frame's RGB and depth).

Geometry comes in as a :class:`Scene`; :func:`scene_of_sample` makes one of an evaluation window.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fr3d_core import rigid
from pipeline.infra.atomic import atomic_path

MAX_POINTS = 20_000  # per cloud on the page (the PLY files keep them all): a few MB of data, smooth to turn
FRUSTUM_M = 0.6  # depth of a drawn camera frustum, metres
CONTEXT_COLOUR = "#9e9e9e"
ORACLE_COLOUR = "#32cd32"
FORECAST_PATH_COLOUR = "#4169e1"


@dataclass
class Cloud:
    """Points in the last context camera (OpenCV axes, metres)."""

    name: str
    xyz: np.ndarray  # (n, 3)
    rgb: np.ndarray | None = None  # (n, 3) uint8 colours; None: one colour (the horizon's)


@dataclass
class HorizonView:
    """What the page shows at one horizon."""

    label: str  # "1s" or "t+3"
    steps: int  # forecast steps after the last context frame
    seconds: float | None  # seconds after the last context frame, where the clock is known
    clouds: list[Cloud]  # the forecast's first; then e.g. the Oracle's
    images: list[tuple[str, np.ndarray]]  # (caption, (H, W, 3) uint8) depth pictures beside the scene


@dataclass
class Scene:
    """Everything :func:`write_viewer` draws. Cameras are camera-to-world in the last context camera."""

    title: str
    lines: list[str]  # what the forecast is of: input, models, frames (shown under the title)
    K: np.ndarray  # (3, 3) intrinsics of the pictures (for the frusta)
    size: tuple[int, int]  # (H, W) of the pictures
    context: Cloud
    context_cameras: np.ndarray  # (N, 4, 4), the last context frame's the identity
    forecast_cameras: np.ndarray  # (S, 4, 4), one per forecast step; S = the longest horizon's steps
    horizons: list[HorizonView]
    context_images: list[tuple[str, np.ndarray]] = field(default_factory=list)  # (caption, (H, W, 3) uint8)
    oracle_cameras: np.ndarray | None = None  # (S, 4, 4) the teacher on the real future frames, where known


# ------------------------------------------------------------------------------------------ the figure


def _shown(xyz: np.ndarray) -> np.ndarray:
    """OpenCV camera axes -> the page's: x right, z forward, up (= -y), so the ground is level."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return np.stack([xyz[:, 0], xyz[:, 2], -xyz[:, 1]], 1)


def _f4(values: np.ndarray) -> dict:
    """A plotly.js typed array (base64 little-endian float32): a quarter of the size of JSON numbers."""
    return {"dtype": "f4", "bdata": base64.b64encode(np.asarray(values, "<f4").tobytes()).decode("ascii")}


def _thin(cloud: Cloud, limit: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray | None]:
    """At most ``limit`` of the cloud's points, evenly spread over its pixel order (deterministic)."""
    n = len(cloud.xyz)
    keep = np.linspace(0, n - 1, limit).round().astype(int) if n > limit else np.arange(n)
    return cloud.xyz[keep], None if cloud.rgb is None else cloud.rgb[keep]


def _points_trace(cloud: Cloud, colour: str, horizon: int, visible: bool = True) -> dict:
    xyz, rgb = _thin(cloud)
    s = _shown(xyz)
    colours = colour if rgb is None else ["#%02x%02x%02x" % tuple(int(c) for c in p) for p in rgb]
    return {"type": "scatter3d", "mode": "markers", "name": cloud.name, "x": _f4(s[:, 0]), "y": _f4(s[:, 1]),
            "z": _f4(s[:, 2]), "marker": {"size": 1.6, "color": colours}, "hoverinfo": "skip",
            "visible": visible, "meta": {"horizon": horizon}}


def frustum_segments(c2w: np.ndarray, K: np.ndarray, size: tuple[int, int], depth: float = FRUSTUM_M) -> np.ndarray:
    """(8, 2, 3) line segments of a camera's frustum to ``depth`` metres: apex to the four image corners, then
    the rectangle of the corners; in the frame ``c2w`` maps to."""
    H, W = size
    uv = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    corners = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)], 1) * depth
    corners = rigid.apply(np.asarray(c2w, float), corners)
    apex = np.asarray(c2w, float)[:3, 3]
    return np.array([[apex, c] for c in corners] + [[corners[i], corners[(i + 1) % 4]] for i in range(4)])


def _lines_trace(name: str, segments: list[np.ndarray], colour: str, width: float, horizon: int = -1,
                 legend: bool = True) -> dict:
    """Line segments (each (2, 3) or a polyline (k, 3)) as one trace, polylines apart by gaps."""
    xs, ys, zs = [], [], []
    for seg in segments:
        s = _shown(seg)
        xs += [*s[:, 0].tolist(), None]
        ys += [*s[:, 1].tolist(), None]
        zs += [*s[:, 2].tolist(), None]
    return {"type": "scatter3d", "mode": "lines", "name": name, "x": xs, "y": ys, "z": zs,
            "line": {"color": colour, "width": width}, "hoverinfo": "name", "showlegend": legend,
            "meta": {"horizon": horizon}}


def _path_trace(name: str, centres: np.ndarray, colour: str, labels: list[str]) -> dict:
    s = _shown(centres)
    return {"type": "scatter3d", "mode": "lines+markers", "name": name, "x": s[:, 0].tolist(),
            "y": s[:, 1].tolist(), "z": s[:, 2].tolist(), "text": labels, "hoverinfo": "text+name",
            "line": {"color": colour, "width": 5}, "marker": {"size": 3, "color": colour}, "meta": {"horizon": -1}}


def horizon_colours(n: int) -> list[str]:
    """``n`` colours from near (yellow) to far (purple) in time: matplotlib's plasma, its bright end first."""
    from matplotlib import colormaps

    cmap = colormaps["plasma"]
    ts = [0.85] if n == 1 else np.linspace(0.85, 0.1, n)
    return ["#%02x%02x%02x" % tuple(int(255 * c) for c in cmap(float(t))[:3]) for t in ts]


def figure(scene: Scene) -> dict:
    """The plotly figure (data, layout) of a scene; every trace's ``meta.horizon`` is the index of the horizon
    it belongs to (-1: shown at every horizon), which the page's slider reads."""
    colours = horizon_colours(len(scene.horizons))
    data = [_points_trace(scene.context, CONTEXT_COLOUR, -1)]
    last = len(scene.horizons) - 1
    for i, (h, colour) in enumerate(zip(scene.horizons, colours)):
        for j, c in enumerate(h.clouds):
            data.append(_points_trace(c, colour if j == 0 else ORACLE_COLOUR, i, visible=i == last))
    paths = [("context cameras", scene.context_cameras, CONTEXT_COLOUR, "context"),
             ("forecast path", scene.forecast_cameras, FORECAST_PATH_COLOUR, "step")]
    if scene.oracle_cameras is not None:
        paths.append(("Oracle path", scene.oracle_cameras, ORACLE_COLOUR, "step"))
    eye = np.eye(4)[None]
    for name, cams, colour, kind in paths:
        cams = np.asarray(cams, float) if kind == "context" else np.concatenate([eye, np.asarray(cams, float)])
        labels = ([f"context {i + 1 - len(cams)}" for i in range(len(cams))] if kind == "context"
                  else [f"step {k}" for k in range(len(cams))])
        data.append(_path_trace(name, cams[:, :3, 3], colour, labels))
    data.append(_lines_trace("context frusta", [s for c in scene.context_cameras for s in
                                                frustum_segments(c, scene.K, scene.size)], CONTEXT_COLOUR, 2))
    for i, (h, colour) in enumerate(zip(scene.horizons, colours)):
        segs = list(frustum_segments(scene.forecast_cameras[h.steps - 1], scene.K, scene.size))
        data.append(_lines_trace(f"camera at {when(h.label)}", segs, colour, 6 if i == last else 2, i, legend=False))
    axis = {"backgroundcolor": "#16181d", "gridcolor": "#3a3f4b", "zerolinecolor": "#555b66",
            "color": "#c8ccd4", "showspikes": False}
    layout = {"paper_bgcolor": "#0f1115", "font": {"color": "#c8ccd4", "family": "sans-serif", "size": 11},
              "margin": {"l": 0, "r": 0, "t": 0, "b": 0}, "showlegend": True, "uirevision": "keep",
              "legend": {"x": 0.01, "y": 0.99, "bgcolor": "rgba(15,17,21,0.7)"},
              "scene": {"aspectmode": "data", "dragmode": "orbit",
                        "xaxis": {**axis, "title": {"text": "x, right (m)"}},
                        "yaxis": {**axis, "title": {"text": "z, forward (m)"}},
                        "zaxis": {**axis, "title": {"text": "up (m)"}},
                        # from behind and above the cameras, looking down the road ahead
                        "camera": {"eye": {"x": -0.25, "y": -1.45, "z": 0.75},
                                   "center": {"x": 0, "y": -0.2, "z": -0.15}, "up": {"x": 0, "y": 0, "z": 1}}}}
    return {"data": data, "layout": layout}


# ------------------------------------------------------------------------------------------- the page


def png_data_uri(rgb: np.ndarray) -> str:
    """An (H, W, 3) uint8 RGB picture as a ``data:image/png;base64,...`` URI."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(np.asarray(rgb, np.uint8)[..., ::-1]))
    if not ok:
        raise OSError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def plotly_bundle() -> tuple[str, str]:
    """(plotly.js source, its version line): the bundle the installed ``plotly`` package ships."""
    from plotly.offline import get_plotlyjs

    js = get_plotlyjs()
    first = next((line.strip(" */") for line in js.splitlines()[:4] if "plotly.js v" in line), "plotly.js")
    return js, first


def _script_safe(text: str) -> str:
    """Text that cannot end the <script> element it is written into."""
    return text.replace("</", "<\\/")


PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>
body {{ margin: 0; background: #0f1115; color: #c8ccd4; font: 13px/1.4 sans-serif; }}
header {{ padding: 8px 14px; border-bottom: 1px solid #262a33; }}
header h1 {{ font-size: 15px; margin: 0 0 2px 0; color: #e8eaee; }}
header p {{ margin: 0; color: #8f96a3; font-size: 12px; }}
main {{ display: flex; height: calc(100vh - 64px); min-height: 420px; }}
#scene {{ flex: 1 1 auto; min-width: 0; }}
aside {{ flex: 0 0 340px; overflow-y: auto; padding: 10px 12px; border-left: 1px solid #262a33; }}
aside img {{ width: 100%; image-rendering: pixelated; border: 1px solid #262a33; display: block; }}
figure {{ margin: 0 0 10px 0; }}
figcaption {{ color: #8f96a3; font-size: 12px; margin-bottom: 2px; }}
#controls {{ margin-bottom: 12px; }}
#horizon {{ width: 100%; }}
#horizon-label {{ font-weight: bold; color: #e8eaee; }}
</style>
<script>{plotly_js}</script>
</head><body>
<header><h1>{title}</h1><p>{lines}</p></header>
<main><div id="scene"></div>
<aside>
<div id="controls">
<div>forecast horizon: <span id="horizon-label"></span></div>
<input id="horizon" type="range" min="0" max="{last}" step="1" value="{last}" aria-label="forecast horizon">
<label><input id="all-horizons" type="checkbox"> all horizons at once</label>
</div>
<div id="horizon-images"></div>
<div id="context-images">{context_images}</div>
<p style="color:#8f96a3;font-size:11px">Coordinates: the last context camera, metres of the teacher (x right,
z forward, up). Depth: near red, far blue. {bundle}, embedded: this page loads nothing.</p>
</aside></main>
<script type="application/json" id="fr3d-figure">{figure}</script>
<script type="application/json" id="fr3d-horizons">{horizons}</script>
<script>
(function () {{
  const fig = JSON.parse(document.getElementById("fr3d-figure").textContent);
  const horizons = JSON.parse(document.getElementById("fr3d-horizons").textContent);
  const gd = document.getElementById("scene");
  const slider = document.getElementById("horizon"), all = document.getElementById("all-horizons");
  const label = document.getElementById("horizon-label"), images = document.getElementById("horizon-images");
  // traces of one horizon (meta.horizon >= 0): its clouds are shown at that horizon (or all), its frustum thick
  function show(h) {{
    const clouds = [], frusta = [];
    gd.data.forEach(function (t, i) {{
      if (!t.meta || t.meta.horizon < 0) return;
      (t.mode === "lines" ? frusta : clouds).push(i);
    }});
    Plotly.restyle(gd, {{visible: clouds.map(function (i) {{
      return all.checked || gd.data[i].meta.horizon === h; }})}}, clouds);
    Plotly.restyle(gd, {{"line.width": frusta.map(function (i) {{
      return gd.data[i].meta.horizon === h ? 6 : 2; }})}}, frusta);
    const H = horizons[h];
    label.textContent = H.text;
    images.innerHTML = "";
    H.images.forEach(function (im) {{
      const f = document.createElement("figure"), c = document.createElement("figcaption"), i = document.createElement("img");
      c.textContent = im.caption; i.src = im.src; i.alt = im.caption;
      f.appendChild(c); f.appendChild(i); images.appendChild(f);
    }});
    gd.dataset.horizon = String(h);
  }}
  Plotly.newPlot(gd, fig.data, fig.layout, {{displaylogo: false, responsive: true}}).then(function () {{
    slider.addEventListener("input", function () {{ show(parseInt(slider.value, 10)); }});
    all.addEventListener("change", function () {{ show(parseInt(slider.value, 10)); }});
    show(parseInt(slider.value, 10));
    window.fr3dViewerReady = true;
  }});
}})();
</script>
</body></html>
"""


def _figure_html(caption: str, rgb: np.ndarray) -> str:
    return (f'<figure><figcaption>{html.escape(caption)}</figcaption>'
            f'<img src="{png_data_uri(rgb)}" alt="{html.escape(caption)}"></figure>')


def when(label: str) -> str:
    """A horizon's label as a time after the last context frame: "1s" -> "t+1s"; "t+3" (frames) stays."""
    return label if label.startswith("t+") else f"t+{label}"


def _horizon_text(h: HorizonView) -> str:
    steps = f"{h.steps} step{'s' if h.steps != 1 else ''}"
    return f"{when(h.label)} ({steps}" + (f", {h.seconds:g} s)" if h.seconds is not None else ")")


def render_page(scene: Scene) -> str:
    """The page's HTML text."""
    js, bundle = plotly_bundle()
    horizons = [{"text": _horizon_text(h), "images": [{"caption": c, "src": png_data_uri(im)} for c, im in h.images]}
                for h in scene.horizons]
    return PAGE.format(title=html.escape(scene.title), lines="<br>".join(html.escape(x) for x in scene.lines),
                       plotly_js=_script_safe(js), last=len(scene.horizons) - 1, bundle=html.escape(bundle),
                       context_images="".join(_figure_html(c, im) for c, im in scene.context_images),
                       figure=_script_safe(json.dumps(figure(scene), separators=(",", ":"), allow_nan=False)),
                       horizons=_script_safe(json.dumps(horizons, separators=(",", ":"))))


def write_viewer(path: Path, scene: Scene) -> Path:
    """Write the scene's page (atomically)."""
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(render_page(scene), encoding="utf-8")
    return Path(path)


# ------------------------------------------------------------------------------------ from an evaluation


def scene_of_sample(sample, method: str, motion: np.ndarray | None = None, max_depth: float = 40.0,
                    title: str | None = None, lines: list[str] | None = None) -> Scene | None:
    """The scene of one evaluation window (a :class:`pipeline.stages.evaluate.PictureSample`): ``method``'s forecast,
    the Oracle's path and clouds, the teacher's last context cloud (Copy Last's decode of its tokens) and the
    GT depth beside the forecast's. None when the method forecasts no pose or points, or there is no Copy Last."""
    from fr3d_core.rollout.methods import COPY_LAST, ORACLE
    from pipeline.reporting import rollout_figures as F
    from pipeline.data.images import colourise_depth

    f, copy, orc = (sample.forecasts.get(m) for m in (method, COPY_LAST, ORACLE))
    if f is None or f.c2w is None or not f.points or copy is None or not copy.points:
        return None
    # Copy Last decodes the last context frame's own tokens: the teacher's cloud of that frame, in its camera
    xyz, keep = F.camera_cloud(next(iter(copy.points.values())), np.eye(4), max_depth)
    rgb = sample.rgb_last.reshape(-1, 3)
    if motion is not None:
        rgb = np.where(np.asarray(motion, bool).reshape(-1, 1), np.array(F.MOVING_RGB, np.uint8), rgb)
    to_ctx = F.to_last_context(sample)
    views = []
    for h in sample.horizons:
        clouds = []
        for who, name in ((method, sample.labels[method]), (ORACLE, "Oracle")):
            c = F.cloud(sample, who, h.steps, max_depth) if who in sample.forecasts else None
            if c is not None:
                clouds.append(Cloud(f"{name} {when(h.label)}", c[0]))
        images = [(f"{sample.labels[method]} depth, {when(h.label)}", colourise_depth(f.depth[h.steps]))]
        if orc is not None and h.steps in orc.depth:
            images.append((f"Oracle depth, {when(h.label)}", colourise_depth(orc.depth[h.steps])))
        images.append((f"GT depth, {when(h.label)}", colourise_depth(sample.gt_depth[h.steps])))
        views.append(HorizonView(h.label, h.steps, h.seconds, clouds, images))
    last_depth = next(iter(copy.depth.values()))
    return Scene(
        title=title or f"{sample.sequence}: {sample.labels[method]} forecast after frame {sample.end}",
        lines=lines or [f"window: frames {sample.start}..{sample.end}, {sample.stride} frame(s) per step"],
        K=np.asarray(sample.K, float), size=sample.rgb_last.shape[:2],
        context=Cloud("context (last frame)", xyz, rgb[keep]),
        context_cameras=np.eye(4)[None], forecast_cameras=np.stack([to_ctx @ c for c in f.c2w]),
        horizons=views, context_images=[("last context frame", sample.rgb_last),
                                        ("teacher depth, last context frame", colourise_depth(last_depth))],
        oracle_cameras=None if orc is None or orc.c2w is None else np.stack([to_ctx @ c for c in orc.c2w]))


def write_sample_viewer(path: Path, sample, method: str, motion, max_depth: float, where: str) -> Path | None:
    """The self-contained 3D viewer of an evaluation window; None when ``method``
    forecasts no pose or points."""
    scene = scene_of_sample(sample, method, motion, max_depth,
                            title=f"{where}: {sample.labels[method]} forecast after frame {sample.end}",
                            lines=[f"context frames {sample.start}..{sample.end}, {sample.stride} frame(s) apart; "
                                   f"the Oracle (green) is the teacher on the real future frames"])
    return None if scene is None else write_viewer(path, scene)
