"""Evaluation: metrics and figures."""

from .figures import heatmap_figure, tsne_figure

__all__ = ["heatmap_figure", "tsne_figure"]
