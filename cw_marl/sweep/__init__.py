"""Sweeps (`cw-marl sweep`): a grid of independent solve/train/evaluate jobs on Ray or a process pool."""
