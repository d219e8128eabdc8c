"""Simulator: world, renderer, sensor models, trajectories, scenarios."""
