"""The evaluation's figures: a confusion matrix, and a t-SNE of per-episode features coloured by class."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_densetact.constants import NUM_CLASSES


def plot_confusion(cm: list[list[int]], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cm = np.asarray(cm, dtype=float)
    rows = cm.sum(axis=1, keepdims=True)
    frac = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0)
    fig, ax = plt.subplots(figsize=(4.2, 3.8))
    im = ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            ax.text(
                j,
                i,
                f"{frac[i, j]:.2f}\n({int(cm[i, j])})",
                ha="center",
                va="center",
                color="white" if frac[i, j] > 0.5 else "black",
                fontsize=8,
            )
    ax.set_xticks(range(NUM_CLASSES), [str(k) for k in range(NUM_CLASSES)])
    ax.set_yticks(range(NUM_CLASSES), [str(k) for k in range(NUM_CLASSES)])
    ax.set_xlabel("Predicted layers")
    ax.set_ylabel("True layers")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_tsne(features: np.ndarray, labels: np.ndarray, title: str, path: Path, seed: int = 0) -> bool:
    """t-SNE of ``features`` coloured by class; False (and no file) when there are too few points."""
    if len(features) < 4:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE
    from sklearn.preprocessing import StandardScaler

    x = StandardScaler().fit_transform(features)
    perplexity = float(min(30.0, max(2.0, (len(x) - 1) / 3)))
    emb = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x)
    fig, ax = plt.subplots(figsize=(4.2, 3.8))
    for k in range(NUM_CLASSES):
        sel = labels == k
        if sel.any():
            ax.scatter(emb[sel, 0], emb[sel, 1], s=14, label=f"{k} layer{'s' if k != 1 else ''}")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True
