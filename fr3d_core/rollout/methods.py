"""Evaluation methods: each one turns the windows of a sequence into a :class:`Forecast` per window.

A method is an object with a stable ``id`` (what result tables, statistics and pictures are keyed by), a
display ``label`` (what a report prints) and ``forecast(teacher, windows) -> list[Forecast]``. Adding a
baseline means writing one such class and listing it in :data:`BASELINES`; nothing else changes.

    Oracle            the teacher run on the real future frames (the store's tokens of those frames)
    Copy Last         the last context frame's tokens at every future step (no pose forecast)
    CUT3R-Prompt      the teacher's state after the context, queried with the GT future cameras (depth only)
    Const. velocity   the teacher's last context motion repeated (pose only)
    Ego-warp (GT / CV) the last context depth moved by the GT camera motion, future or past repeated
                      (privileged diagnostics: how much of the Copy-Last-to-Oracle gap ego-motion explains)
    students          autoregressive rollouts of a forecaster (:class:`StudentMethod`)

Roles name the methods the paper's claims are about: :data:`FR3D` (the FR3D under test) and
:data:`FORESIGHT` (the CUT3R-Foresight it is compared with). They follow the students' variants, never their
names, so ``--student mine=w.safetensors`` is checked like the default ``FR3D (A6)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
import torch

from fr3d_core import rigid
from fr3d_core.geometry import forward_warp_depth
from fr3d_core.teacher.raymap import build_raymap
from fr3d_core.teacher.stream import stream
from fr3d_core.teacher.tokens import FrameTokens

FR3D, FORESIGHT = "fr3d", "foresight"  # roles
ORACLE, COPY_LAST, PROMPT, CONST_VEL = "oracle", "copy-last", "cut3r-prompt", "const-velocity"  # baseline ids
EGO_WARP_GT, EGO_WARP_CV = "ego-warp-gt", "ego-warp-cv"  # privileged diagnostics (see EgoWarp)


@dataclass
class Forecast:
    """One method's forecast of one window, per 1-based horizon step: what can be scored."""

    depth: dict[int, np.ndarray] = field(default_factory=dict)  # step -> (H, W) z-depth
    points: dict[int, np.ndarray] = field(default_factory=dict)  # step -> (H, W, 3) self-view pointmap
    c2w: np.ndarray | None = None  # (max_steps, 4, 4) camera-to-world in the teacher's frame, or None
    intrinsics: dict[int, np.ndarray] = field(default_factory=dict)  # step -> (3, 3) where the method decodes K


@dataclass
class Windows:
    """The evaluation windows of one sequence, as every method receives them.

    Context tokens are the store's (the teacher stepped causally up to each window's last context frame);
    the future tokens are the Oracle's alone. Frame indices count from the sequence's first frame.
    """

    sequence: str
    starts: list[int]  # first context frame of each window (B)
    ends: list[int]  # last context frame of each window (B)
    steps: list[int]  # horizon steps to decode, 1-based
    stride: int  # frames per forecast step
    ctx_pose: torch.Tensor  # (B, N, C_z)
    ctx_spatial: torch.Tensor  # (B, N, h, w, C_s)
    future_pose: torch.Tensor  # (B, S, C_z), S = max(steps)
    future_spatial: torch.Tensor  # (B, S, h, w, C_s)
    ctx_c2w: np.ndarray  # (B, 4, 4) the teacher's decoded pose of the last context frame
    prev_c2w: np.ndarray  # (B, 4, 4) ... and of the one before it
    K: np.ndarray  # (T, 3, 3) GT intrinsics at the teacher's input size (CUT3R-Prompt's query cameras)
    c2w_gt: np.ndarray  # (T, 4, 4) GT camera-to-world (CUT3R-Prompt's query cameras)
    images: Callable[[int], torch.Tensor]  # n -> (n, 3, H, W) the first n frames, as the teacher reads them
    # (T, H, W) GT z-depth at the teacher's input size, or None; read only by the privileged ego-warp rows (for
    # the metric scale of the last context frame), never by a forecaster
    depth_gt: np.ndarray | None = None

    @property
    def max_steps(self) -> int:
        return max(self.steps)

    def __len__(self) -> int:
        return len(self.starts)


class Method(Protocol):
    id: str
    label: str
    role: str | None

    def forecast(self, teacher, windows: Windows) -> list[Forecast]: ...


def token_forecasts(teacher, pose: torch.Tensor | None, spatial: torch.Tensor, steps: list[int],
                    pose_for_heads: torch.Tensor) -> list[Forecast]:
    """Decode the forecast tokens of B windows with the teacher's heads at the horizon steps.

    Args:
        pose: (B, S, C_z) forecast pose tokens, or None (the method forecasts no pose).
        spatial: (B, S, h, w, C_s).
        steps: 1-based horizon steps to decode depth at.
        pose_for_heads: (B, C_z) pose token handed to the heads when ``pose`` is None.
    """
    out = [Forecast() for _ in range(spatial.shape[0])]
    with torch.no_grad():
        for k in steps:
            pose_k = pose[:, k - 1] if pose is not None else pose_for_heads
            dec = teacher.decode_geometry(FrameTokens(pose_k, spatial[:, k - 1]), with_intrinsics=False)
            for b, f in enumerate(out):
                f.depth[k] = dec["depth"][b].cpu().numpy()
                f.points[k] = dec["pts3d_self"][b].cpu().numpy()
        if pose is not None:
            c2w = teacher.decode_pose(pose.flatten(0, 1))["camera_pose"].unflatten(0, pose.shape[:2])
            for b, f in enumerate(out):
                f.c2w = c2w[b].double().cpu().numpy()
    return out


class Baseline:
    """A method without weights: its id and label belong to the class; no claim is about it (no role)."""

    id: str
    label: str
    role: str | None = None


class Oracle(Baseline):
    id, label = ORACLE, "Oracle"

    def forecast(self, teacher, w: Windows) -> list[Forecast]:
        return token_forecasts(teacher, w.future_pose, w.future_spatial, w.steps, w.ctx_pose[:, -1])


class CopyLast(Baseline):
    id, label = COPY_LAST, "Copy Last"

    def forecast(self, teacher, w: Windows) -> list[Forecast]:
        last = w.ctx_spatial[:, -1:].expand(-1, w.max_steps, -1, -1, -1)
        return token_forecasts(teacher, None, last, w.steps, w.ctx_pose[:, -1])


class ConstVelocity(Baseline):
    id, label = CONST_VEL, "Const. velocity"

    def forecast(self, teacher, w: Windows) -> list[Forecast]:
        return [Forecast(c2w=rigid.constant_velocity(np.stack([w.prev_c2w[b], w.ctx_c2w[b]]), w.max_steps))
                for b in range(len(w))]


class EgoWarp(Baseline):
    """How far ego-motion alone takes a forecast (a privileged diagnostic, not a forecaster): the teacher's
    depth of the last context frame, brought to metric scale by its median ratio to that frame's GT depth,
    forward-warped into each future camera (:func:`fr3d_core.geometry.forward_warp_depth`). Everything that
    moves on its own stays where it was, and what the camera newly sees is filled from its neighbours.

    ``gt`` motion: the GT camera motion to the future frame (reads the future poses). ``cv`` motion: the GT
    motion between the last two context frames repeated (reads GT past poses only): what a forecaster that
    knew the past ego-motion exactly, and nothing else, could do."""

    motion = "gt"

    def forecast(self, teacher, w: Windows) -> list[Forecast]:
        out = [Forecast() for _ in range(len(w))]
        if w.depth_gt is None:  # pose-only data: nothing to warp or to scale by
            return out
        with torch.no_grad():
            last = teacher.decode_geometry(FrameTokens(w.ctx_pose[:, -1], w.ctx_spatial[:, -1]),
                                           with_intrinsics=False)["depth"].double().cpu().numpy()
        for b, (e, f) in enumerate(zip(w.ends, out)):
            gt_e = w.depth_gt[e]
            ok = (gt_e > 0) & np.isfinite(last[b]) & (last[b] > 0)
            if not ok.any():
                continue
            metric = last[b] * np.median(gt_e[ok] / last[b][ok])
            if self.motion == "gt":
                futures = [w.c2w_gt[e + k * w.stride] for k in w.steps]
            else:
                path = rigid.constant_velocity(w.c2w_gt[[e - w.stride, e]], w.max_steps)
                futures = [path[k - 1] for k in w.steps]
            for k, c2w_k in zip(w.steps, futures):
                f.depth[k] = forward_warp_depth(metric, w.K[e], rigid.invert(c2w_k) @ w.c2w_gt[e], w.K[e + k * w.stride])
        return out


class EgoWarpGT(EgoWarp):
    id, label, motion = EGO_WARP_GT, "Ego-warp, GT future motion (privileged)", "gt"


class EgoWarpCV(EgoWarp):
    id, label, motion = EGO_WARP_CV, "Ego-warp, GT past motion repeated (privileged)", "cv"


class CutPrompt(Baseline):
    """CUT3R-Prompt: step the teacher through the frames up to each window's last context frame ``e`` and
    query its state with the GT cameras of frames e + k * stride (relative to the sequence's first frame)."""

    id, label = PROMPT, "CUT3R-Prompt"

    def forecast(self, teacher, w: Windows) -> list[Forecast]:
        images = w.images(max(w.ends) + 1)
        H, W = images.shape[-2:]
        by_end: dict[int, Forecast] = {}
        with torch.no_grad():
            for s in stream(teacher, (teacher.encode(images[t : t + 1]) for t in range(max(w.ends) + 1))):
                if s.t in w.ends:
                    by_end[s.t] = self._query(teacher, s.state, s.memory, w, s.t, H, W)
        return [by_end[e] for e in w.ends]

    @staticmethod
    def _query(teacher, state, memory, w: Windows, t: int, H: int, W: int) -> Forecast:
        f = Forecast()
        points = prompt_readout(teacher, state, memory, w.c2w_gt, w.K, [t + k * w.stride for k in w.steps], H, W)
        for k, pts in zip(w.steps, points):
            f.depth[k], f.points[k] = pts[..., 2], pts
        return f


def prompt_readout(teacher, state, memory, c2w_gt: np.ndarray, K: np.ndarray, frames: list[int], H: int,
                   W: int) -> list[np.ndarray]:
    """CUT3R-Prompt's readout: ``state`` and ``memory`` queried with the GT camera of each of ``frames`` (pose
    relative to the sequence's first frame, as the state's world is; ``c2w_gt`` (T, 4, 4), ``K`` (T, 3, 3) at the
    teacher's input size), nothing written back; each frame's (H, W, 3) self-view pointmap."""
    rel = np.stack([rigid.invert(c2w_gt[0]) @ c2w_gt[i] for i in frames])
    ray = build_raymap(torch.from_numpy(rel).float(), torch.from_numpy(K[frames]).float(), H, W).to(state.device)
    return [teacher.query(state, memory, ray[i : i + 1], with_intrinsics=False)["pts3d_self"][0].cpu().numpy()
            for i in range(len(frames))]


@dataclass
class StudentMethod:
    """A trained forecaster rolled out autoregressively from the context tokens."""

    id: str
    label: str
    model: torch.nn.Module
    info: dict = field(default_factory=dict)  # the weights' header info (variant, teacher hash, step_s, ...)
    role: str | None = None

    def forecast(self, teacher, w: Windows) -> list[Forecast]:
        return self.rollout(teacher, w.ctx_pose, w.ctx_spatial, w.steps)

    def rollout(self, teacher, ctx_pose: torch.Tensor, ctx_spatial: torch.Tensor, steps: list[int]) -> list[Forecast]:
        """Roll out ``max(steps)`` steps from B context windows and decode the horizon ``steps``: what
        :meth:`forecast` does for an evaluation's windows, for any context tokens (``fr3d forecast``'s clips).

        Args:
            ctx_pose: (B, N, C_z) teacher pose tokens of the context frames.
            ctx_spatial: (B, N, h, w, C_s).
        """
        pose, spatial = self.model.forecast(ctx_pose, ctx_spatial, steps=max(steps))
        pose = pose if self.model.config.pose_stream else None
        return token_forecasts(teacher, pose, spatial, steps, ctx_pose[:, -1])


BASELINES: dict[str, Callable[[], Method]] = {
    m.id: m for m in (Oracle, CopyLast, CutPrompt, ConstVelocity, EgoWarpGT, EgoWarpCV)}
BASELINE_IDS = tuple(BASELINES)
# methods that read the future or GT: never "best" in a table, never what a forecaster is asked to beat
PRIVILEGED = frozenset({ORACLE, EGO_WARP_GT, EGO_WARP_CV})


def assign_roles(students: list[StudentMethod], fr3d: str | None = None, foresight: str | None = None) -> None:
    """Give the FR3D and CUT3R-Foresight roles: the ids asked for, else the first student of variant A6
    (else the first student) and the first of variant A2."""
    ids = [s.id for s in students]
    for want in (fr3d, foresight):
        if want is not None and want not in ids:
            raise ValueError(f"no student {want!r} to give a role to; students: {', '.join(ids) or 'none'}")

    def first(variant: str) -> str | None:
        return next((s.id for s in students if s.info.get("variant") == variant), None)

    fr3d = fr3d or first("A6") or (ids[0] if ids else None)
    foresight = foresight or first("A2")
    for s in students:
        s.role = FR3D if s.id == fr3d else FORESIGHT if s.id == foresight and s.id != fr3d else None
