"""Yardsticks: the paper's published figures, baselines, and the true optima results are
measured against."""
