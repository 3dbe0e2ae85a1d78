"""Commands built on the stages: export one rollout, forecast a clip."""
