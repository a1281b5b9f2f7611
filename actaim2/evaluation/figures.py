"""Figures a person would rather look at than read."""

from __future__ import annotations

import os

import numpy as np
import torch


def tsne_figure(real: torch.Tensor, generated: torch.Tensor, *, real_modes=None, real_clusters=None,
                generated_clusters=None, path: str | os.PathLike, seed: int = 0) -> str:
    """t-SNE of ground-truth versus generated task embeddings, coloured by mode and by cluster.

    Args:
        real: ``[N, ...]`` embeddings from data; generated: ``[M, ...]`` from the mode selector.
        real_modes: ``[N]`` ground-truth mode ids (validation only), or None.
        real_clusters: ``[N]`` assigned clusters; generated_clusters: ``[M]`` the cluster each came from.
        path: PNG to write.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    X = torch.cat([real.flatten(1), generated.flatten(1)]).detach().cpu().numpy()
    n = real.shape[0]
    emb = TSNE(n_components=2, init="pca", random_state=seed, perplexity=min(30, max(5, len(X) // 10))).fit_transform(X)
    panels = [("ground truth, by mode", emb[:n], real_modes), ("ground truth, by cluster", emb[:n], real_clusters),
              ("generated, by cluster", emb[n:], generated_clusters)]
    panels = [p for p in panels if p[2] is not None]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 4.2))
    axes = np.atleast_1d(axes)
    for ax, (title, pts, labels) in zip(axes, panels, strict=True):
        lab = np.asarray(labels.cpu() if isinstance(labels, torch.Tensor) else labels)
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=lab, cmap="tab10", s=6, vmin=0, vmax=9)
        ax.scatter(emb[:n, 0], emb[:n, 1], c="lightgrey", s=2, zorder=0) if title.startswith("generated") else None
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(*sc.legend_elements(), fontsize=7, loc="best", markerscale=0.7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


@torch.no_grad()
def heatmap_figure(model, views: torch.Tensor, embeddings: torch.Tensor, *, path: str | os.PathLike, stage: int = 1,
                   labels=None) -> str:
    """The action predictor's heatmaps for several task embeddings of one observation (the paper's figure 11).

    Args:
        model: an :class:`~actaim2.modules.action_predictor.ActionPredictor`.
        views: ``[V, C, S, S]`` orthographic views of the observation.
        embeddings: ``[K, ...]`` task embeddings (e.g. one per cluster).
        stage: the key pose to show.
        labels: row labels (default ``cluster k``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tensordict import TensorDict

    from .. import keys

    K, V = embeddings.shape[0], views.shape[0]
    td = TensorDict({keys.ORTHO_VIEWS: views.expand(K, *views.shape), keys.TASK_EMBEDDING: embeddings,
                     keys.STAGE: torch.full((K,), stage, dtype=torch.long)}, [K])
    heat = model(td).get((keys.ACTION_PREDICTOR, "heatmap_logits"))
    prob = heat.flatten(2).softmax(-1).reshape_as(heat).cpu().numpy()
    rgb = views[:, :3].permute(0, 2, 3, 1).clamp(0, 1).cpu().numpy()
    names = list(getattr(model.config, "views", [f"view {v}" for v in range(V)]))
    fig, axes = plt.subplots(K, V, figsize=(2.0 * V, 2.0 * K), squeeze=False)
    for k in range(K):
        for v in range(V):
            ax = axes[k, v]
            ax.imshow(rgb[v])
            ax.imshow(prob[k, v], cmap="jet", alpha=0.55)
            ax.set_xticks([])
            ax.set_yticks([])
            if k == 0:
                ax.set_title(names[v], fontsize=9)
            if v == 0:
                ax.set_ylabel(labels[k] if labels else f"cluster {k}", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)
