"""Evaluation on the simulator against ground truth (the paper's hold experiment, and later fault runs)."""
