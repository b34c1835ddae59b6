"""Evaluation: labelled folders, methods side by side, scores, reports and plots."""
