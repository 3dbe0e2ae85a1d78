"""Rollout evaluation's pure core: the methods that forecast a window, and the scoring of a forecast."""
