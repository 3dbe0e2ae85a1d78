"""Serve the stage flows as deployments of a local Prefect server (``make serve``).

    prefect deployment run 'extract-tokens/default' --param split=val --watch

Deployment names: ``<flow>/default`` for render-world, ingest-frames, extract-tokens, train-teacher,
train-student, evaluate-rollouts. Prefect addresses a deployment as ``<flow name>/<deployment name>``;
``default`` is the one deployment served of each flow. ``make serve-stop`` stops this process before the
server (on SIGTERM it pauses its deployments through the API).
"""

from __future__ import annotations

from prefect import serve

from flows.data import ingest_frames_flow, render_world_flow
from flows.evaluate import evaluate_rollouts_flow
from flows.student import train_student_flow
from flows.teacher import train_teacher_flow
from flows.tokens import extract_tokens_flow

DEPLOYMENT = "default"


def deployments():
    return [f.to_deployment(name=DEPLOYMENT) for f in (render_world_flow, ingest_frames_flow, extract_tokens_flow,
                                                       train_teacher_flow, train_student_flow,
                                                       evaluate_rollouts_flow)]


if __name__ == "__main__":
    serve(*deployments())
