"""The files of one ``fr3d forecast`` (the list is in :mod:`pipeline.tools.forecast`), written into a folder.

Each writer takes ``r``, the :class:`pipeline.tools.forecast.ForecastResult` of the forecast.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cache_schema import constants as C
from pipeline.data import images
from pipeline.infra.atomic import atomic_path
from pipeline.tools.export import GlbMesh, horizon_file_name, write_glb, write_ply_points
from pipeline.reporting.rollout_figures import camera_cloud
from pipeline.reporting.viewer import (
    CONTEXT_COLOUR,
    FORECAST_PATH_COLOUR,
    Cloud,
    HorizonView,
    Scene,
    frustum_segments,
    horizon_colours,
    when,
    write_viewer,
)

FRAME = "last context camera, OpenCV axes (x right, y down, z forward), teacher metres"
FORMAT = "fr3d-forecast"
FORMAT_VERSION = 1


def depth_png_rule() -> dict:
    return {"scale": C.DEPTH_PNG_SCALE, "rule": f"uint16; metres = value / {C.DEPTH_PNG_SCALE:g}; 0 = no depth "
                                                f"(or beyond {C.DEPTH_PNG_MAX_M:.0f} m)"}


def _rgb01(hex_colour: str) -> tuple[float, float, float]:
    return tuple(int(hex_colour[i : i + 2], 16) / 255 for i in (1, 3, 5))


def clouds(r) -> dict:
    """Name -> (points (n, 3) in the last context camera, last context RGB (n, 3) uint8): the context frame's
    and each horizon's forecast."""
    rgb = r.ctx.rgb[-1].reshape(-1, 3)
    xyz, keep = camera_cloud(r.ctx_points, np.eye(4), r.cfg.max_depth)
    out = {"context": (xyz, rgb[keep])}
    cams = r.forecast_cameras()
    for h in r.window.horizons:
        xyz, keep = camera_cloud(r.points(h.steps), cams[h.steps - 1], r.cfg.max_depth)
        out[h.label] = (xyz, rgb[keep])
    return out


def scene(r, cl: dict) -> Scene:
    """The viewer's scene of a forecast."""
    views = [HorizonView(h.label, h.steps, h.steps * r.window.stride * r.window.frame_s,
                         [Cloud(f"forecast {when(h.label)}", cl[h.label][0])],
                         [(f"forecast depth, {when(h.label)}", images.colourise_depth(r.forecast.depth[h.steps]))])
             for h in r.window.horizons]
    ctx = r.ctx
    lines = [f"{r.clip.kind} {r.clip.source}, {r.clip.fps:g} frames/s; context frames "
             f"{', '.join(map(str, ctx.indices))} ({r.window.stride} apart)",
             f"teacher {r.teacher['preset']} ({r.teacher['sha256'][:12]}), student {r.student['label']} "
             f"({Path(r.student['weights']).name}); intrinsics: {r.K_source}"]
    name = r.clip.source if r.clip.kind == "manifest" else "/".join(Path(r.clip.source).resolve().parts[-2:])
    return Scene(title=f"fr3d forecast: {name}",
                 lines=lines, K=r.K, size=ctx.rgb.shape[1:3], context=Cloud("context (last frame)", *cl["context"]),
                 context_cameras=r.context_cameras(), forecast_cameras=r.forecast_cameras(), horizons=views,
                 context_images=[("last context frame", ctx.rgb[-1]),
                                 ("teacher depth, last context frame", images.colourise_depth(r.ctx_depth))])


def glb_meshes(r, cl: dict) -> list[GlbMesh]:
    """The context cloud in its colours, each horizon's in the viewer's colour, the camera path and frusta."""
    colours = horizon_colours(len(r.window.horizons))
    meshes = [GlbMesh("context", cl["context"][0], 0, rgb=cl["context"][1])]
    for h, c in zip(r.window.horizons, colours):
        xyz = cl[h.label][0]
        meshes.append(GlbMesh(f"forecast_{horizon_file_name(h.label)}", xyz, 0,
                              rgb=np.tile(np.round(np.array(_rgb01(c)) * 255).astype(np.uint8), (len(xyz), 1))))
    ctx, fc = r.context_cameras(), r.forecast_cameras()
    meshes.append(GlbMesh("camera_path", np.concatenate([ctx[:, :3, 3], fc[:, :3, 3]]), 3, _rgb01(FORECAST_PATH_COLOUR)))
    frusta = [s for c in ctx for s in frustum_segments(c, r.K, r.ctx.rgb.shape[1:3])]
    meshes.append(GlbMesh("context_frusta", np.concatenate(frusta), 1, _rgb01(CONTEXT_COLOUR)))
    for h, c in zip(r.window.horizons, colours):
        meshes.append(GlbMesh(f"frustum_{horizon_file_name(h.label)}",
                              frustum_segments(fc[h.steps - 1], r.K, r.ctx.rgb.shape[1:3]).reshape(-1, 3), 1,
                              _rgb01(c)))
    return meshes


def _save_png(path: Path, rgb: np.ndarray) -> str:
    with atomic_path(path) as tmp:
        images.write_rgb(tmp, rgb)
    return path.name


def write_forecast(r, folder: Path, out: Path) -> dict:
    """Every output of ``r`` into ``folder`` (``out``: where the folder will be, for the record); returns the
    record written as ``forecast.json``. File names in the record are relative to the folder."""
    folder = Path(folder)
    cl = clouds(r)
    files: dict[str, str] = {}
    horizons = []
    for h in r.window.horizons:
        name = horizon_file_name(h.label)
        depth = r.forecast.depth[h.steps].astype(np.float32)
        with atomic_path(folder / f"depth_{name}.png") as tmp:
            images.write_depth(tmp, depth)
        np.save(folder / f"depth_{name}.npy", depth)
        _save_png(folder / f"depth_{name}_colour.png", images.colourise_depth(depth))
        write_ply_points(folder / f"forecast_{name}.ply", *cl[h.label])
        hfiles = {"depth_png": f"depth_{name}.png", "depth_npy": f"depth_{name}.npy",
                  "depth_colour_png": f"depth_{name}_colour.png", "ply": f"forecast_{name}.ply"}
        files.update({f"{k}_{name}": v for k, v in hfiles.items()})
        horizons.append({"label": h.label, "asked_s": h.seconds, "steps": h.steps,
                         "seconds": h.steps * r.window.stride * r.window.frame_s, "files": hfiles})
    write_ply_points(folder / "context.ply", *cl["context"])
    files["context_ply"] = "context.ply"
    files["context_rgb_png"] = _save_png(folder / "context_rgb.png", r.ctx.rgb[-1])
    files["context_depth_colour_png"] = _save_png(folder / "context_depth_colour.png",
                                                  images.colourise_depth(r.ctx_depth))
    write_glb(folder / "scene.glb", glb_meshes(r, cl), generator="fr3d forecast")
    files["scene_glb"] = "scene.glb"
    write_viewer(folder / "forecast.html", scene(r, cl))
    files["html"] = "forecast.html"
    record = _record(r, horizons, files, out)
    with atomic_path(folder / "forecast.json") as tmp:
        tmp.write_text(json.dumps(record, indent=1))
    return record


def _record(r, horizons: list[dict], files: dict, out: Path) -> dict:
    clip, w, ctx = r.clip, r.window, r.ctx
    t = clip.timestamps(max(ctx.indices) + 1)
    return {
        "format": FORMAT, "version": FORMAT_VERSION,
        "input": {"source": clip.source, "kind": clip.kind, "fps": clip.fps, "source_fps": clip.source_fps,
                  "frames": clip.length, "size": list(ctx.input_size)},
        "frames_used": {
            "context": [{"index": i, "name": clip.names[i] if i < len(clip.names) else str(i),
                         "time_s": (int(t[i]) - int(t[0])) / 1e9} for i in ctx.indices],
            "teacher_read": ({"first": 0, "last": ctx.read - 1, "count": ctx.read} if ctx.source == "teacher"
                             else None),
            "tokens": "teacher run on the frames" if ctx.source == "teacher" else f"token store {ctx.source}"},
        "window": {"start": w.start, "last_context_frame": ctx.indices[-1], "frame_stride": w.stride,
                   "step_s": w.stride * w.frame_s, "context": w.context},
        "horizons": horizons,
        "cameras": {"frame": FRAME, "context": r.context_cameras().tolist(),
                    "forecast": r.forecast_cameras().tolist(),
                    "forecast_steps": list(range(1, len(r.forecast.c2w) + 1))},
        "intrinsics": {"K": r.K.tolist(), "size": list(ctx.rgb.shape[1:3]), "source": r.K_source,
                       "given": list(r.cfg.intrinsics) if r.cfg.intrinsics is not None else None},
        "depth_png": depth_png_rule(), "max_depth_m": r.cfg.max_depth,
        "models": {"teacher": r.teacher, "student": r.student},
        "files": files, "out": str(out),
    }
