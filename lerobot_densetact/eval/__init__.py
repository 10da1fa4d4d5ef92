"""Evaluation of a trained layer classifier: per-episode predictions, metrics, the static-grasp baseline
and the figures. ``densetact evaluate`` (``cli/evaluate.py``) puts them together."""
