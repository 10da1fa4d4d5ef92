"""The flag groups that several ``densetact`` commands take, defined once, so that the commands share this
module instead of importing one another: the dataset reference (``--dataset.repo_id``,
``--dataset.root``), a written dataset's Hub flags (``.push_to_hub``, ``.private``, ``.tags``, as
``lerobot-record`` names them), the check of the split flags, and the ``lerobot-train`` flag that turns
experiment tracking off in the commands a run prints or starts. The rules the flags follow are in
docs/architecture.md, "Flags"."""

from __future__ import annotations

from dataclasses import dataclass, fields

from lerobot_densetact.errors import DenseTactError


@dataclass
class DatasetRef:
    """A local LeRobot dataset, named as lerobot-train names it (``--dataset.repo_id``, ``--dataset.root``)."""

    # Dataset identifier, e.g. `me/cloth`.
    repo_id: str = ""
    # Local folder of the dataset (holding meta/info.json). Default: $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None

    def require(self) -> None:
        """Refuse a reference with no repo id, which every command that reads a dataset needs."""
        if not self.repo_id:
            raise DenseTactError("--dataset.repo_id is required (and usually --dataset.root).")


@dataclass
class HubDatasetRef(DatasetRef):
    """A dataset a command writes and can upload, with ``lerobot-record``'s Hub flags."""

    # Upload the dataset to the Hub as its repo_id once written (`<your Hub user or organisation>/<name>`,
    # not `local/...`), as lerobot-record's --dataset.push_to_hub does, with a DenseTact dataset card
    # (lerobot_densetact/data/card.py).
    push_to_hub: bool = False
    # Upload it as a private dataset.
    private: bool = False
    # The uploaded dataset's tags, besides densetact, tactile and layer-detection.
    tags: list[str] | None = None


def check_split_flags(rule: str, fractions: list[float]) -> None:
    """``--split_rule`` and ``--split_fractions`` name a split that :func:`make_split` can make."""
    from lerobot_densetact.data.split import SPLIT_RULES, make_split

    if rule not in SPLIT_RULES:
        raise DenseTactError(
            f"--split_rule must be one of {', '.join(SPLIT_RULES)} ({'; '.join(f'{k}: {v}' for k, v in SPLIT_RULES.items())}), "
            f"got {rule!r}."
        )
    try:
        make_split([0], fractions=fractions, rule=rule)
    except ValueError as err:
        raise DenseTactError(f"--split_fractions: {err}") from None


def tracking_off_flag() -> str:
    """The ``lerobot-train`` flag that keeps a run off experiment tracking, on the installed LeRobot.

    0.6 logs to Weights & Biases only when asked (``--wandb.enable``). 0.7 logs to Trackio unless told not
    to: locally when logged out of the Hub, and to a private Space ``<user>/lerobot-trackio`` when logged in,
    which a demo run should not create.
    """
    from lerobot.configs.train import TrainPipelineConfig

    tracker = "trackio" if "trackio" in {f.name for f in fields(TrainPipelineConfig)} else "wandb"
    return f"--{tracker}.enable=false"
