"""Reading wrench checkpoints: the plugin's (safetensors or ``torch.save``, with their config) and the lab's
``force_sensor_N.pth`` (its ``DenseNet_Force`` under ``checkpoint['model']``, with DataParallel's prefixes)."""

from __future__ import annotations

import json
import pickle
import re
from pathlib import Path

import torch
from torch import nn

from lerobot_densetact.errors import DenseTactError

from .config import DEFAULT_BACKBONE, HIDDEN, PAPER_WRENCH_RANGES, WrenchEstimatorConfig
from .network import WrenchNet


def lab_config() -> WrenchEstimatorConfig:
    """How the lab's recorder fed its network (src/vtnf_camera/vtnf_camera/dtv2_cam_pub.py, ``rectifyimg``
    and ``input_width``): the 640 px square at the sensor's centre of a 1024x768 frame, unresized, into
    DenseNet-161 and the lab's head, mapped onto its ranges."""
    return WrenchEstimatorConfig(
        fov=None,
        crop_size=640,
        input_size=640,
        ranges=list(PAPER_WRENCH_RANGES),
        backbone=DEFAULT_BACKBONE,
        head="lab",
    )


def key_summary(message: str) -> str:
    lines = [line.strip() for line in message.splitlines()[1:] if line.strip()]
    return (" ".join(lines)[:300] + " ") if lines else ""


def _is_safetensors(path: Path) -> bool:
    if path.suffix == ".safetensors":
        return True
    with path.open("rb") as f:
        head = f.read(9)
    return len(head) == 9 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") < path.stat().st_size


def read_checkpoint(path: Path, trust_pickle: bool) -> tuple[WrenchEstimatorConfig, dict]:
    """The config and the WrenchNet state dict a checkpoint file holds, whatever its format."""
    if _is_safetensors(path):
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (no __iter__)
        except Exception as e:
            raise DenseTactError(
                f"{path} is corrupt: it is no readable safetensors file ({e}). Copy it again, or refit with "
                "`densetact calibrate-wrench`."
            ) from None
        try:
            config_dict = json.loads(meta.get("config", "{}"))
        except json.JSONDecodeError as e:
            raise DenseTactError(f"{path} is corrupt: its config metadata is no JSON ({e}).") from None
        return WrenchEstimatorConfig.from_dict(config_dict, str(path)), state
    try:
        saved = torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except pickle.UnpicklingError as e:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if found:
            raise DenseTactError(
                f"{path} holds pickled Python objects besides tensors ({found.group(1)}: a whole pickled "
                "model, or an optimizer's classes), which loading with weights_only=True refuses. If you trust "
                "the file, "
                f"convert it once: `densetact calibrate-wrench --convert={path} --trust_pickle=true "
                "--output_path=wrench.safetensors`, and use the converted file."
            ) from None
        raise DenseTactError(
            f"{path} is corrupt or not a wrench checkpoint (torch.load: {e}); copy it again or re-save it "
            "with WrenchEstimator.save."
        ) from None
    except (ModuleNotFoundError, AttributeError) as e:  # trust_pickle: the pickled classes are not here
        raise DenseTactError(
            f"{path} pickles classes that cannot be imported here ({e}): in the code that trained it, save "
            "torch.save({'model': model.state_dict()}, 'force_sensor_N.pth') and load that file."
        ) from None
    except Exception as e:
        raise DenseTactError(
            f"{path} is corrupt or not a wrench checkpoint (torch.load: {str(e).splitlines()[0]}); copy it "
            "again (a truncated download?) or re-save it with WrenchEstimator.save."
        ) from None
    if isinstance(saved, nn.Module):  # a whole pickled model (trust_pickle only)
        saved = {"model": saved.state_dict()}
    if not isinstance(saved, dict):
        raise DenseTactError(
            f"{path} holds a {type(saved).__name__}, no 'state_dict' (WrenchEstimator.save) or 'model' (the "
            "lab's force_sensor_N.pth): save the estimator with WrenchEstimator.save."
        )
    if "state_dict" in saved:
        config = WrenchEstimatorConfig.from_dict(dict(saved.get("config") or {}), str(path))
        return config, saved["state_dict"]
    if "model" in saved or (saved and all(isinstance(v, torch.Tensor) for v in saved.values())):
        lab = saved.get("model", saved)
        if isinstance(lab, nn.Module):
            lab = lab.state_dict()
        if not isinstance(lab, dict):
            raise DenseTactError(f"{path}: checkpoint['model'] is a {type(lab).__name__}, not a state dict.")
        try:
            state = convert_lab_state_dict(lab)
        except DenseTactError as e:
            raise DenseTactError(f"{path} is mismatched: {e}") from None
        return lab_config(), state
    raise DenseTactError(
        f"{path} holds no 'state_dict' (WrenchEstimator.save) or 'model' (the lab's force_sensor_N.pth), "
        f"only {sorted(saved)[:8]}: save the estimator with WrenchEstimator.save."
    )


def _strip_module(key: str) -> str:
    return ".".join(part for part in key.split(".") if part != "module")


def convert_lab_state_dict(lab: dict) -> dict:
    """The lab's calibration weights (``force_sensor_N.pth``'s ``checkpoint['model']``) as the state dict of
    :class:`WrenchNet` with the lab's head: DenseNet-161 (its 1000-way classifier included), then
    ``force_head.fc1`` 1000-500 and ``force_head.fc2`` 500-6, with no activation (``DenseNet_Force`` in
    src/vtnf_camera/vtnf_camera/Img2Depth/networks/STForce.py).

    DataParallel's ``module.`` path components are dropped; each DenseNet-161 tensor is found by the end
    of its name (``encoder.densenet.features.denseblock1...``, ``...classifier.weight``, whatever module
    holds them), and the two head layers by their shapes (500x1000 and 6x500, with their biases). A tensor
    that cannot be found raises, naming it."""
    lab = {_strip_module(k): v for k, v in lab.items() if isinstance(v, torch.Tensor)}
    with torch.device("meta"):  # the names and shapes only: no memory, no initialisation
        target = WrenchNet(DEFAULT_BACKBONE, "lab").state_dict()
    if set(lab) == set(target):
        return lab
    out, used, missing = {}, set(), []
    for key, ref in target.items():
        if not key.startswith("backbone."):
            continue
        suffix = key[len("backbone.") :]
        hits = [k for k in lab if (k == suffix or k.endswith("." + suffix)) and lab[k].shape == ref.shape]
        if len(hits) == 1:
            out[key] = lab[hits[0]]
            used.add(hits[0])
        else:
            missing.append(suffix)
    if missing:
        raise DenseTactError(
            f"it is not a DenseNet-161 + 1000-{HIDDEN}-6 network: {len(missing)} DenseNet-161 tensors are not "
            f"in it (e.g. {missing[:3]})."
        )
    for layer, shape in (("head.0", (HIDDEN, 1000)), ("head.1", (6, HIDDEN))):
        weights = [k for k in lab if k not in used and k.endswith("weight") and tuple(lab[k].shape) == shape]
        if len(weights) != 1:
            raise DenseTactError(
                f"it is not a DenseNet-161 + 1000-{HIDDEN}-6 network: found {len(weights)} linear layers of "
                f"shape {shape} (wanted one): {weights[:4]}."
            )
        bias = weights[0][: -len("weight")] + "bias"
        if bias not in lab or tuple(lab[bias].shape) != (shape[0],):
            raise DenseTactError(f"it is not a DenseNet-161 + 1000-{HIDDEN}-6 network: {bias} is missing.")
        out[f"{layer}.weight"], out[f"{layer}.bias"] = lab[weights[0]], lab[bias]
        used.update((weights[0], bias))
    return out
