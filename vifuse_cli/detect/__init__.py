"""Red-tag detection: camera models, segmentation, pairing, tracking, landmarks, bearings.

Entry point: :func:`detect_dataset` (``vifuse detect OUT/``).
"""

from vifuse_cli.detect.dataset import detect_dataset

__all__ = ["detect_dataset"]
