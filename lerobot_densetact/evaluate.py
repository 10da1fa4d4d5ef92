"""Evaluate a trained layer classifier on the test episodes of a prepared dataset.

One prediction per episode: by default from the window that starts at the episode's frame 0 (the grasp
and the rub, as in the paper, where a trial is one window); ``windows="all"`` averages the class
probabilities of windows starting every ``n_frames // 2`` frames instead. Outputs: test accuracy,
per-class accuracy, confusion matrix (PNG), t-SNE of the latent features (PNG), a JSON file, and the same for
a static-grasp baseline in the manner of the ReSkin work (Tirumala et al. 2022): kNN on joints + wrench
averaged over the frames just before the rub starts (the settled grasp), fitted on the training episodes.

The rub start is detected from the data, never from the label: the first frame where the distal joints
have moved more than a quarter of their largest excursion from the closed pose; when the distal joints
never move, the end of closing (the proximal joints' speed falls below 10% of its peak) is used.

Windows are read straight from the parquet files with pyarrow (LeRobotDataset turns every (2, 96, 128)
array into nested Python lists, about 60 ms per array: a 200-frame window of both sensors takes ~25 s).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lerobot_densetact.constants import NUM_CLASSES, POSITION_FEATURES, WRENCH_FEATURES
from lerobot_densetact.data.labels import parse_task
from lerobot_densetact.data.split import load_split

logger = logging.getLogger(__name__)

OBS_STATE = "observation.state"
DISTAL = ("left_distal.pos", "right_distal.pos")
PROXIMAL = ("left_proximal.pos", "right_proximal.pos")


class CheckpointError(ValueError):
    """The checkpoint cannot be read (missing or corrupt files)."""


# ---- loading -------------------------------------------------------------------------------------------


def load_policy(path: str | Path, device: str = "cpu"):
    """The policy and its saved preprocessor; a :class:`CheckpointError` names what is wrong."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_densetact.policies.layer_classifier import LayerClassifierConfig, LayerClassifierPolicy

    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(
            f"No checkpoint folder at {path} (expected .../checkpoints/<step>/pretrained_model)."
        )
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json"):
        if not (path / name).is_file():
            raise CheckpointError(f"The checkpoint at {path} has no {name}: it is incomplete.")
    try:
        config = LayerClassifierConfig.from_pretrained(path, cli_overrides=[f"--device={device}"])
        policy = LayerClassifierPolicy.from_pretrained(path, config=config)
        pre, _ = make_pre_post_processors(
            config, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
        )
    except CheckpointError:
        raise
    except Exception as err:  # safetensors, JSON and draccus errors all mean an unreadable checkpoint
        raise CheckpointError(
            f"The checkpoint at {path} is corrupt or not a layer_classifier checkpoint: {type(err).__name__}: {err}"
        ) from err
    if config.type != "layer_classifier":
        raise CheckpointError(
            f"The checkpoint at {path} is a {config.type!r} policy, not a layer_classifier."
        )
    policy.eval()
    return policy, pre


def check_compatible(policy, meta) -> None:
    """An error when the policy's inputs do not match the dataset's features."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_densetact.policies.layer_classifier.modeling_layer_classifier import (
        PREPARE_HINT,
        check_inputs_match,
        required_input_keys,
    )

    cfg = policy.config
    missing_flow = [
        k for k in required_input_keys(cfg) if k.startswith("observation.flow.") and k not in meta.features
    ]
    if missing_flow:
        raise ValueError(f"The dataset {meta.repo_id!r} has no {missing_flow}: {PREPARE_HINT}.")
    check_inputs_match(
        cfg.input_features or {}, dataset_to_policy_features(meta.features), where=f"dataset {meta.repo_id!r}"
    )
    names = list((meta.features.get(OBS_STATE) or {}).get("names") or [])
    if cfg.uses_state and cfg.state_feature_names and names != list(cfg.state_feature_names):
        raise ValueError(
            f"observation.state of {meta.repo_id!r} is named {names}, the model was trained on "
            f"{cfg.state_feature_names}."
        )


# ---- reading episodes -------------------------------------------------------------------------------


def column_to_numpy(column) -> np.ndarray:
    """A (nested) list column of fixed-size arrays as one float32 array (rows, *shape), without Python lists."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(arr, pa.ExtensionArray):  # datasets' ArrayND extension types wrap nested lists
        arr = arr.storage
    n_rows = len(arr)
    shape = []
    while (
        pa.types.is_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        n = len(arr)
        arr = arr.flatten()
        shape.append(len(arr) // max(n, 1))
    return arr.to_numpy(zero_copy_only=False).astype(np.float32).reshape(n_rows, *shape)


class EpisodeReader:
    """Whole episodes of a LeRobot dataset as numpy arrays, read per episode with pyarrow."""

    def __init__(self, root: str | Path, keys: list[str]):
        import pyarrow.dataset as pads

        self.root = Path(root)
        self.keys = keys
        self.dataset = pads.dataset(self.root / "data", format="parquet")

    def episode(self, index: int) -> dict[str, np.ndarray]:
        import pyarrow.dataset as pads

        table = self.dataset.to_table(
            columns=["frame_index", *self.keys], filter=pads.field("episode_index") == int(index)
        )
        order = np.argsort(table.column("frame_index").to_numpy())
        return {key: column_to_numpy(table.column(key))[order] for key in self.keys}


def window(arrays: dict[str, np.ndarray], start: int, n_frames: int, stride: int) -> dict[str, torch.Tensor]:
    """One window (1, n_frames, ...) from ``start`` with LeRobot's layout: past the end, the last frame
    repeated and ``<key>_is_pad`` true."""
    length = len(next(iter(arrays.values())))
    idx = start + stride * np.arange(n_frames)
    pad = idx >= length
    idx = np.minimum(idx, length - 1)
    out: dict[str, torch.Tensor] = {}
    for key, arr in arrays.items():
        out[key] = torch.from_numpy(arr[idx]).unsqueeze(0)
        out[f"{key}_is_pad"] = torch.from_numpy(pad).unsqueeze(0)
    return out


def rub_start(state: np.ndarray, names: list[str]) -> int:
    """The frame where the rub starts, from the joints (see the module docstring)."""
    distal = state[:, [names.index(n) for n in DISTAL]]
    excursion = np.abs(distal - distal[0]).max(axis=1)
    if excursion.max() > 1e-3:
        return int(np.argmax(excursion > 0.25 * excursion.max()))
    proximal = state[:, [names.index(n) for n in PROXIMAL]]
    speed = np.abs(np.diff(proximal, axis=0)).sum(axis=1)
    if speed.max() <= 0:
        return 0
    peak = int(np.argmax(speed))
    slow = np.flatnonzero(speed[peak:] < 0.1 * speed.max())
    return int(peak + slow[0] + 1) if slow.size else len(state) - 1


def static_grasp_features(state: np.ndarray, names: list[str], n_frames: int = 5) -> np.ndarray:
    """Joints + wrench averaged over the ``n_frames`` frames before the rub starts."""
    t = rub_start(state, names)
    lo, hi = max(0, t - n_frames), max(1, t)
    cols = [names.index(n) for n in (*POSITION_FEATURES, *WRENCH_FEATURES)]
    return state[lo:hi, cols].mean(axis=0)


# ---- metrics and figures ------------------------------------------------------------------------------


def metrics(labels: np.ndarray, preds: np.ndarray) -> dict:
    from sklearn.metrics import confusion_matrix

    cm = confusion_matrix(labels, preds, labels=list(range(NUM_CLASSES)))
    per_class = {str(k): (float(cm[k, k] / cm[k].sum()) if cm[k].sum() else None) for k in range(NUM_CLASSES)}
    return {
        "accuracy": float((labels == preds).mean()) if len(labels) else float("nan"),
        "n_correct": int((labels == preds).sum()),
        "n_episodes": int(len(labels)),
        "per_class_accuracy": per_class,
        "confusion_matrix": cm.tolist(),
    }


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


# ---- the evaluation ------------------------------------------------------------------------------------


@dataclass
class EvaluationOptions:
    split: str = "test"
    windows: str = "first"  # first | all
    batch_size: int = 4
    knn_k: int = 5
    grasp_frames: int = 5
    tsne: bool = True
    update_checkpoint: bool = True  # write test_results.json + README.md beside the checkpoint


def evaluate(
    policy_path,
    repo_id: str,
    root,
    output_dir=None,
    options: EvaluationOptions | None = None,
    device: str = "cpu",
) -> dict:
    from lerobot.datasets import LeRobotDatasetMetadata

    options = options or EvaluationOptions()
    if options.windows not in ("first", "all"):
        raise ValueError(f"windows must be 'first' or 'all', got {options.windows!r}.")
    policy, pre = load_policy(policy_path, device=device)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    check_compatible(policy, meta)
    cfg = policy.config
    root = Path(meta.root)
    split = load_split(root)
    if options.split not in split:
        raise ValueError(f"{root}/meta/split.json has no {options.split!r} split.")
    episodes = sorted(int(e) for e in split[options.split])
    train_eps = sorted(int(e) for e in split.get("train", []))
    if cfg.train_episodes is not None and set(cfg.train_episodes) & set(episodes):
        overlap = sorted(set(cfg.train_episodes) & set(episodes))
        raise ValueError(f"Episodes {overlap[:10]} of the {options.split!r} split were used for training.")
    out_dir = Path(output_dir) if output_dir else Path("outputs/evaluate") / repo_id.split("/")[-1]
    out_dir.mkdir(parents=True, exist_ok=True)

    names = list((meta.features.get(OBS_STATE) or {}).get("names") or [])
    model_keys = [k for k in (cfg.input_features or {}) if k in meta.features]
    state_keys = [OBS_STATE] if OBS_STATE in meta.features else []
    reader = EpisodeReader(root, sorted(set(model_keys) | set(state_keys)))
    tasks = {int(i): t for i, t in zip(meta.episodes["episode_index"], meta.episodes["tasks"], strict=True)}

    labels, preds, probs_all, latents, test_grasp = [], [], [], [], []
    for ep in tqdm(episodes, desc=f"Evaluating {options.split} episodes", unit="episode"):
        arrays = reader.episode(ep)
        task = tasks[ep][0] if isinstance(tasks[ep], list) else tasks[ep]
        label = parse_task(task).layers
        length = len(next(iter(arrays.values())))
        starts = [0]
        if options.windows == "all":
            hop = max(1, cfg.n_frames // 2)
            last = max(0, length - cfg.window_span)
            starts = list(range(0, last + 1, hop))
        model_arrays = {k: arrays[k] for k in model_keys}
        p_sum, z_sum = 0.0, 0.0
        for i in range(0, len(starts), options.batch_size):
            chunk = [
                window(model_arrays, s, cfg.n_frames, cfg.frame_stride)
                for s in starts[i : i + options.batch_size]
            ]
            batch = {k: torch.cat([c[k] for c in chunk]) for k in chunk[0]}
            batch["task"] = [task] * len(chunk)
            batch = pre(batch)
            p_sum = p_sum + policy.predict_layers(batch).sum(0).cpu()
            z_sum = z_sum + policy.embed(batch).sum(0).cpu()
        probs = p_sum / len(starts)
        labels.append(label)
        preds.append(int(probs.argmax()))
        probs_all.append(probs.tolist())
        latents.append((z_sum / len(starts)).numpy())
        if state_keys and names:
            test_grasp.append(static_grasp_features(arrays[OBS_STATE], names, options.grasp_frames))

    labels_np, preds_np = np.asarray(labels), np.asarray(preds)
    results = {
        "dataset": repo_id,
        "dataset_root": str(root),
        "policy_path": str(policy_path),
        "split": options.split,
        "windows": options.windows,
        "window": {"n_frames": cfg.n_frames, "frame_stride": cfg.frame_stride, "start": 0},
        "episodes": episodes,
        "labels": labels,
        "predictions": preds,
        "probabilities": probs_all,
        **metrics(labels_np, preds_np),
    }
    plot_confusion(
        results["confusion_matrix"],
        f"Layer classifier: test accuracy {results['accuracy']:.3f}",
        out_dir / "confusion_matrix.png",
    )
    figures = {"confusion_matrix": "confusion_matrix.png"}
    if options.tsne and plot_tsne(
        np.stack(latents), labels_np, "t-SNE of the classifier's latent", out_dir / "tsne.png"
    ):
        figures["tsne"] = "tsne.png"

    if test_grasp and train_eps:
        results["baseline"] = static_grasp_baseline(
            reader, names, tasks, train_eps, np.stack(test_grasp), labels_np, options, out_dir, figures
        )
    results["figures"] = figures
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    if options.update_checkpoint:
        write_results_beside_checkpoint(policy, Path(policy_path), results)
    return results


def fit_static_grasp_knn(train_x: np.ndarray, train_y: np.ndarray, k: int):
    """The baseline's classifier: kNN on standardised static-grasp features (k at most the train size)."""
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    k = max(1, min(k, len(train_x)))
    return make_pipeline(StandardScaler(), KNeighborsClassifier(n_neighbors=k)).fit(train_x, train_y), k


def static_grasp_baseline(reader, names, tasks, train_eps, test_x, test_y, options, out_dir, figures) -> dict:
    train_x, train_y = [], []
    for ep in tqdm(train_eps, desc="Static-grasp baseline: training episodes", unit="episode"):
        state = reader.episode(ep)[OBS_STATE]
        task = tasks[ep][0] if isinstance(tasks[ep], list) else tasks[ep]
        layers = parse_task(task).layers
        if layers >= NUM_CLASSES:
            continue
        train_x.append(static_grasp_features(state, names, options.grasp_frames))
        train_y.append(layers)
    knn, k = fit_static_grasp_knn(np.stack(train_x), np.asarray(train_y), options.knn_k)
    pred = knn.predict(test_x)
    res = {
        "method": f"kNN (k={k}) on joints + wrench averaged over the {options.grasp_frames} frames before the rub",
        "predictions": pred.tolist(),
        **metrics(test_y, pred),
    }
    plot_confusion(
        res["confusion_matrix"],
        f"Static-grasp kNN: test accuracy {res['accuracy']:.3f}",
        out_dir / "confusion_matrix_baseline.png",
    )
    figures["confusion_matrix_baseline"] = "confusion_matrix_baseline.png"
    if options.tsne and plot_tsne(
        test_x, test_y, "t-SNE of static-grasp features", out_dir / "tsne_baseline.png"
    ):
        figures["tsne_baseline"] = "tsne_baseline.png"
    return res


def write_results_beside_checkpoint(policy, path: Path, results: dict) -> None:
    """``test_results.json`` beside the weights, and the model card rewritten with the test accuracy."""
    from lerobot_densetact.policies.layer_classifier.model_card import RESULTS_FILE, write_model_card

    keep = (
        "dataset",
        "split",
        "windows",
        "accuracy",
        "n_correct",
        "n_episodes",
        "per_class_accuracy",
        "confusion_matrix",
    )
    summary = {k: results[k] for k in keep}
    if "baseline" in results:
        summary["baseline_accuracy"] = results["baseline"]["accuracy"]
    try:
        (path / RESULTS_FILE).write_text(json.dumps(summary, indent=2))
        write_model_card(policy.config, path)
    except OSError as err:
        logger.warning(f"Could not write the results beside the checkpoint {path}: {err}")
