"""The embedded default dataset: a procedurally rendered driving world with exact ground truth.

``config`` holds the typed settings and split presets, ``paths`` smooth kinematic paths, ``scenario``
draws a town, an ego trajectory and moving agents for one sequence, ``raycast`` renders a frame
(RGB, z-depth, instance ids, motion mask) by casting rays against the ground plane and oriented boxes.
"""

from fr3d_core.synthetic.config import CameraSpec, SplitSpec, TownStyle, WorldConfig, default_world
from fr3d_core.synthetic.scenario import Scenario, make_scenario
from fr3d_core.synthetic.raycast import FrameRender, render_frame

__all__ = [
    "CameraSpec",
    "FrameRender",
    "Scenario",
    "SplitSpec",
    "TownStyle",
    "WorldConfig",
    "default_world",
    "make_scenario",
    "render_frame",
]
