"""Trajectory metrics (via evo), comparison runner, plots."""
