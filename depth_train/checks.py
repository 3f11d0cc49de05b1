"""The training verbs' checks at the door: the run folder and what the run writes, the rigs'
number of cameras against the network's views, the history, TensorBoard."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from sfm_pseudo.atomic import TEMP_JOURNAL, is_temporary
from sfm_pseudo.errors import InputError
from sfm_pseudo.lock import LOCK_NAME

from .config import ModelConfig, TrainConfig
from .distributed import check_device


def ring_size(scenes, option: str) -> int:
    """The number of ring cameras, the same in every scene (the networks take a fixed number of
    views); InputError naming `option` otherwise."""
    sizes = sorted({len(m.ring) for m in scenes})
    if len(sizes) != 1:
        raise InputError(
            option,
            "",
            f"scenes with rings of {', '.join(map(str, sizes))} cameras: one network takes "
            "one number of views (run the rigs apart)",
        )
    return sizes[0]


def check_views(model, scenes, checkpoint: Path, option: str) -> None:
    """InputError unless the scenes' rings have as many cameras as the network takes views."""
    views = ring_size(scenes, option)
    if views != model.cfg.num_views:
        raise InputError(
            checkpoint,
            "model.num_views",
            f"the network takes {model.cfg.num_views} views; the "
            f"scenes' rings have {views} cameras",
        )


def check_run_folder(run: Path) -> None:
    """InputError (nothing written) unless `run` can be a run folder: new or empty, or one that
    train wrote (its config.json a TrainConfig's fields), and writable."""
    from sfm_pseudo.run import check_writable

    run = Path(run)
    check_writable(run, "run")
    if not run.exists() or all(
        p.name in (LOCK_NAME, TEMP_JOURNAL) or is_temporary(p) for p in run.iterdir()
    ):
        return  # new, or empty but for a run's lock or its temporaries
    try:
        doc = json.loads((run / "config.json").read_text())
        ours = isinstance(doc, dict) and {"stage", "model"} <= set(doc) <= set(
            TrainConfig.__dataclass_fields__
        )
    except (OSError, ValueError):
        ours = False
    if not ours:
        raise InputError(
            "run",
            str(run),
            "a folder that is not a training run (no config.json written by "
            "sfm-pseudo train): give a new or empty folder",
        )
    read_history(run / "history.json")


def check_run_outputs(run: Path, *, tensorboard: bool) -> None:
    """InputError naming the path, before any step, when something the run writes at its end
    or on the way is in the way: checkpoints/ or tensorboard/ a file (or unwritable),
    history.png or config.json a folder."""
    from sfm_pseudo.run import check_writable

    run = Path(run)
    folders = [run / "checkpoints"] + ([run / "tensorboard"] if tensorboard else [])
    for folder in folders:
        if folder.exists() and not folder.is_dir():
            raise InputError(folder, "", "is a file where the run writes a folder")
        if folder.is_dir():
            check_writable(folder, str(folder))
    for file in (run / "history.png", run / "history.json", run / "config.json"):
        if file.exists() and not file.is_file():
            raise InputError(file, "", "is in the way of a file the run writes (not a file)")


def check_tensorboard() -> None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise InputError(
            "tensorboard",
            "",
            "needs the tensorboard package: pip install 'sfm-pseudo[tensorboard]'",
        ) from None


def tensorboard_writer(run: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(Path(run) / "tensorboard"))


def read_history(path: Path) -> list[dict]:
    """A run's history.json (the epochs' loss means), [] when there is none; InputError naming
    the file when it is not a list of objects with an integer epoch."""
    if not Path(path).is_file():
        return []
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, "", f"not a readable history ({exc})") from None
    if not isinstance(doc, list) or not all(
        isinstance(r, dict) and isinstance(r.get("epoch"), int) for r in doc
    ):
        raise InputError(path, "", "not a history written by sfm-pseudo train (a list of epochs)")
    return doc


def check_start(cfg: TrainConfig, *, pseudo_dir: Path | None, run: Path) -> None:
    """What a run needs before it loads any data: the pseudo depths its losses read, a run
    folder it may write (and what it writes there), the device, TensorBoard."""
    if cfg.stage == "pretrain" and pseudo_dir is None:
        raise InputError(
            "pseudo_dir", "", "pretraining needs the pseudo-depth caches (--pseudo DIR)"
        )
    if cfg.stage == "finetune" and cfg.finetune_pseudo_weight > 0 and pseudo_dir is None:
        raise InputError(
            "finetune_pseudo_weight",
            str(cfg.finetune_pseudo_weight),
            "needs the pseudo-depth caches (--pseudo DIR)",
        )
    check_run_folder(run)
    check_run_outputs(run, tensorboard=cfg.tensorboard)
    check_device(cfg.device)
    if cfg.tensorboard:
        check_tensorboard()


def fit_to_data(cfg: TrainConfig, data, *, run: Path, init: Path | None) -> TrainConfig:
    """`cfg` for the loaded scenes (`data`, a SurroundDataset): a new network takes the rigs'
    number of cameras (one the user set, a trained one's, is refused when it differs), and the
    motion terms need what they read (tracks, world poses); InputError naming the field."""
    mc = cfg.model
    views = ring_size(data.scenes, "manifests")
    if views != mc.num_views:  # a new network takes the rig's cameras; a trained one cannot
        if init is not None or (Path(run) / "checkpoints" / "last.pt").is_file():
            raise InputError(
                "manifests",
                "",
                f"rings of {views} cameras; the network of the run or of --init "
                f"takes {mc.num_views} views",
            )
        if mc.num_views != ModelConfig.num_views:  # set by the user: never replaced
            raise InputError(
                "model.num_views",
                str(mc.num_views),
                f"the scenes' rings have {views} cameras: set it to {views} or leave it",
            )
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(mc, num_views=views))
    if cfg.track_weight > 0 and not data.has_track_partners():
        raise InputError(
            "track_weight",
            str(cfg.track_weight),
            "needs pseudo depths with temporal tracks "
            "(--pseudo DIR of a triangulate run with tracks, on scenes of 3+ frames)",
        )
    world = any(
        fr.world_from_camera(m.cameras[m.ring[0]]) is not None
        for m in data.scenes
        for fr in m.frames
    )
    if cfg.velocity_weight > 0 and not world:
        raise InputError(
            "velocity_weight",
            str(cfg.velocity_weight),
            "no scene has world poses to take the "
            "camera travel from (T_world_from_rig or T_world_from_cam)",
        )
    return cfg
