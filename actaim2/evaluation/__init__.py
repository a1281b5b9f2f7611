"""Evaluation: metrics and figures."""

from .figures import tsne_figure

__all__ = ["tsne_figure"]
