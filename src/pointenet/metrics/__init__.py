"""Benchmark metrics."""

from .classification import confusion_matrix, mean_class_accuracy, overall_accuracy, per_class_accuracy

__all__ = ["confusion_matrix", "overall_accuracy", "mean_class_accuracy", "per_class_accuracy"]
