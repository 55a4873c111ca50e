"""Experiment operations: W&B sweep specs expanded and run offline, and their result tables."""
