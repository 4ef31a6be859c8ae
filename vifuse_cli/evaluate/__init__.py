"""Evaluation against motion capture: ground truth (truth.py), errors (metrics.py), per-window
table (evaluation.py), summary / report / TUM files (report.py), plots (plots.py), and the stage
entry point :func:`evaluate_dataset` (stage.py) behind ``vifuse evaluate``."""

from vifuse_cli.evaluate.stage import evaluate_dataset
from vifuse_cli.evaluate.truth import TruthConfig, truth_config

__all__ = ["TruthConfig", "evaluate_dataset", "truth_config"]
