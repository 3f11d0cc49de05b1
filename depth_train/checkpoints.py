"""Checkpoints: how train writes them (atomically, a full disk named), reads them (torch's
weights-only unpickler: a crafted file cannot run code) and what of their config defines a
run (what a resume must keep)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch
from torch import nn

from sfm_pseudo.atomic import atomic_path
from sfm_pseudo.errors import InputError

from .config import TrainConfig
from .networks import SurroundDepthModel

# may change when a run resumes
RUNTIME_FIELDS = (
    "epochs",
    "device",
    "num_workers",
    "save_every",
    "keep_checkpoints",
    "tensorboard",
    "log_every",
)


# read by finetuning only: a preset sets them for both stages, and they do not define a pretraining
FINETUNE_ONLY_FIELDS = ("finetune_pseudo_weight", "finetune_pseudo_shape")


CHECKPOINT_NAME = re.compile(r"epoch_\d{3,}\.pt")  # what Trainer.save names an epoch's checkpoint


def save_state(state: dict, path: Path) -> None:
    """torch.save, atomically, with a full disk reported as OSError "No space left on device"
    (torch itself says only "enforce fail ... unexpected pos")."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        sink = _Sink(f)
        try:
            torch.save(state, sink)
        except RuntimeError:
            if sink.error is not None:
                raise OSError(sink.error.errno, sink.error.strerror, str(path)) from None
            raise


class _Sink:
    """A file object for torch.save that remembers the OSError its writes met."""

    def __init__(self, f):
        self.f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def flush(self) -> None:
        self.f.flush()


def with_defaults(config: dict, defaults: dict) -> dict:
    """config with the fields it lacks taken from defaults, nested dicts (the model) too."""
    out = {k: v for k, v in defaults.items() if k not in config}
    for k, v in config.items():
        out[k] = (
            with_defaults(v, defaults[k])
            if isinstance(v, dict) and isinstance(defaults.get(k), dict)
            else v
        )
    return out


def defining(config: dict) -> dict:
    """The fields of a TrainConfig that define a run (what a resume must keep): all but the
    runtime settings, so a run can be extended (more epochs) or moved to another device, and
    for a pretraining all but the fields only finetuning reads."""
    skip = RUNTIME_FIELDS + (FINETUNE_ONLY_FIELDS if config.get("stage") == "pretrain" else ())
    return {k: v for k, v in json.loads(json.dumps(config)).items() if k not in skip}


def load_checkpoint(path: Path) -> dict:
    """A checkpoint written by Trainer.save; InputError naming the file when it is missing,
    unreadable (truncated, corrupt) or not one of ours."""
    # weights_only: torch's unpickler builds tensors and plain containers only, so a crafted
    # .pt cannot run code (what save() writes needs nothing more: state dicts, a config dict)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(path, "", "checkpoint not found") from None
    # torch raises RuntimeError, pickle errors, EOFError, ... for bad files
    except Exception as exc:
        raise InputError(
            path, "", f"not a readable checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    missing = [
        k for k in ("model", "config", "epoch") if not isinstance(state, dict) or k not in state
    ]
    if missing:
        raise InputError(path, missing[0], "missing: not a checkpoint written by sfm-pseudo train")
    if not isinstance(state["model"], dict):
        raise InputError(
            path, "model", "not a state dict: not a checkpoint written by sfm-pseudo train"
        )
    bad = [
        k
        for k, v in state["model"].items()
        if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    if bad:
        raise InputError(
            path,
            f"model.{bad[0]}",
            f"NaN or infinite weights in {len(bad)} tensors (a diverged run?)",
        )
    state["config"] = json.loads(json.dumps(state["config"]))  # tuples -> lists, as in config.json
    return state


def checkpoint_config(path: Path, state: dict | None = None) -> TrainConfig:
    """The TrainConfig a checkpoint was trained with (InputError naming the file)."""
    state = state if state is not None else load_checkpoint(path)
    try:
        return TrainConfig.from_dict(state["config"])
    except ValueError as exc:
        raise InputError(path, "config", str(exc)) from None


def model_from_checkpoint(path: Path) -> SurroundDepthModel:
    state = load_checkpoint(path)
    model = SurroundDepthModel(checkpoint_config(path, state).model)
    load_weights(model, state, path)
    return model.eval()


def load_weights(model: nn.Module, state: dict, path: Path) -> None:
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise InputError(
            path, "model", f"weights do not fit this network ({str(exc).splitlines()[0]})"
        ) from None
