"""Training runs and their folders: the metric start, determinism, extending a run, refusing
locked folders and bad options, the collectives' device, the finetuning pseudo-depth term.
(tests/test_train.py holds what needs its pretrained checkpoint; a module to a test worker.)"""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from cli import main
from conftest import small_model
from depth_train.checkpoints import load_checkpoint
from depth_train.config import TrainConfig
from depth_train.train import Trainer
from sfm_pseudo.atomic import new_temporary
from sfm_pseudo.errors import InputError

SMALL = small_model()


def test_an_untrained_network_can_start_at_the_median_pseudo_depth(
    surround_scene, surround_pseudo, tmp_path
):
    """The metric preset's start: the first step's median pred / pseudo depth is near 1, where the
    recipe's disparity 0.5 starts at 0.022 (the pretrained fixture of test_train_convergence.py)."""
    cfg = TrainConfig(
        stage="pretrain", epochs=1, model=SMALL, save_every=1, init_depth_from_pseudo=True
    )
    history = Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=tmp_path / "r").train(
        progress=False
    )
    assert 0.8 < history[0]["scale_pseudo"] < 1.25
    finetune = TrainConfig(stage="finetune", epochs=1, model=SMALL, init_depth_from_pseudo=True)
    with pytest.raises(InputError, match="init_depth_from_pseudo"):
        Trainer(finetune, [surround_scene], pseudo_dir=None, run=tmp_path / "f")


def test_training_is_deterministic_on_cpu(surround_scene, surround_pseudo, tmp_path):
    cfg = TrainConfig(stage="pretrain", epochs=2, model=SMALL, save_every=2)
    a = Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=tmp_path / "a").train(
        progress=False
    )
    b = Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=tmp_path / "b").train(
        progress=False
    )
    assert a == b


def test_pretrain_without_pseudo_depth_is_a_usage_error(surround_scene, tmp_path):
    res = CliRunner().invoke(
        main,
        [
            "train",
            "--stage",
            "pretrain",
            "--manifests",
            str(surround_scene),
            "--run",
            str(tmp_path / "r"),
        ],
    )
    assert res.exit_code == 2 and "--pseudo" in res.output


def test_a_run_can_be_extended_and_moved_but_not_redefined(
    surround_scene, surround_pseudo, tmp_path
):
    import dataclasses

    cfg = TrainConfig(stage="pretrain", epochs=1, model=SMALL)
    Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=tmp_path / "r").train(
        progress=False
    )
    # A user's checkpoint beside ours, and a temporary that kill -9 left mid-write (issue 31:
    # --keep-checkpoints gave a traceback on epoch_0_best.pt; the temporary stayed for good).
    (tmp_path / "r" / "checkpoints" / "epoch_0_best.pt").write_text("mine")
    killed = new_temporary(tmp_path / "r" / "checkpoints" / "epoch_002.pt")
    killed.write_text("half a checkpoint")
    # Runtime settings may change; keep_checkpoints=1 then leaves the newest epoch alone.
    longer = dataclasses.replace(cfg, epochs=2, num_workers=0, save_every=2, keep_checkpoints=1)
    resumed = Trainer(longer, [surround_scene], pseudo_dir=surround_pseudo, run=tmp_path / "r")
    assert resumed.epoch == 1
    assert [h["epoch"] for h in resumed.train(progress=False)] == [2]
    assert load_checkpoint(tmp_path / "r" / "checkpoints" / "last.pt")["epoch"] == 2
    assert sorted(
        p.name for p in (tmp_path / "r" / "checkpoints").iterdir() if not p.name.startswith(".")
    ) == [
        "epoch_002.json",
        "epoch_002.pt",
        "epoch_0_best.pt",
        "last.pt",
    ]
    assert (tmp_path / "r" / "checkpoints" / "epoch_0_best.pt").read_text() == "mine"
    assert not killed.exists()
    with pytest.raises(InputError, match="lr differ"):
        Trainer(
            dataclasses.replace(longer, lr=1e-3),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=tmp_path / "r",
        )
    # A checkpoint from before an option existed had that option's default: it resumes, unless
    # the option is now set to something else.
    last = tmp_path / "r" / "checkpoints" / "last.pt"
    state = torch.load(last, weights_only=True)
    del state["config"]["track_weight"], state["config"]["model"]["precision"]
    torch.save(state, last)
    assert (
        Trainer(
            dataclasses.replace(longer, epochs=3),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=tmp_path / "r",
        ).epoch
        == 2
    )
    with pytest.raises(InputError, match="track_weight differ"):
        Trainer(
            dataclasses.replace(longer, epochs=3, track_weight=1.0),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=tmp_path / "r",
        )
    with pytest.raises(InputError, match="model differ"):
        Trainer(
            dataclasses.replace(
                longer, epochs=3, model=dataclasses.replace(SMALL, precision="bf16")
            ),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=tmp_path / "r",
        )
    # What only finetuning reads does not define a pretraining run (a preset that gained a
    # finetuning term still extends the pretraining it made before).
    assert (
        Trainer(
            dataclasses.replace(
                longer, epochs=3, finetune_pseudo_weight=0.5, finetune_pseudo_shape=True
            ),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=tmp_path / "r",
        ).epoch
        == 2
    )


def test_train_refuses_a_locked_run_folder_and_scenes_without_targets(
    surround_scene, surround_pseudo, tmp_path
):
    import os
    import socket

    from conftest import write_variant

    run = tmp_path / "locked"
    run.mkdir()
    (run / ".sfm-pseudo.lock").write_text(
        json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "stage": "train"})
    )
    args = [
        "train",
        "--stage",
        "pretrain",
        "--manifests",
        str(surround_scene),
        "--pseudo",
        str(surround_pseudo),
        "--epochs",
        "1",
        "--size",
        "96x64",
        "--set",
        "model.cvt_depth=1",
    ]
    res = CliRunner().invoke(main, args + ["--run", str(run)])
    assert res.exit_code == 2 and "another sfm-pseudo run holds" in res.output
    assert not (run / "config.json").exists()

    def two_frames(doc):
        doc["frames"] = doc["frames"][:2]

    short = write_variant(surround_scene, tmp_path, two_frames)
    res = CliRunner().invoke(
        main,
        [
            "train",
            "--stage",
            "finetune",
            "--manifests",
            str(short),
            "--run",
            str(tmp_path / "none"),
            "--epochs",
            "1",
        ],
    )
    assert res.exit_code == 2 and "no training samples" in res.output
    assert not (tmp_path / "none" / "checkpoints").exists()

    def no_world_poses(doc):
        for fr in doc["frames"]:
            fr["T_world_from_rig"] = None
            fr.pop("T_world_from_cam", None)

    blind = write_variant(surround_scene, tmp_path, no_world_poses, "blind.json")
    res = CliRunner().invoke(
        main,
        [
            "train",
            "--stage",
            "finetune",
            "--manifests",
            str(blind),
            "--run",
            str(tmp_path / "blind"),
            "--epochs",
            "1",
            "--set",
            "velocity_weight=0.1",
        ],
    )
    assert (
        res.exit_code == 2
        and "velocity_weight" in res.output
        and "no scene has world poses" in res.output
    )
    res = CliRunner().invoke(
        main, args + ["--run", str(tmp_path / "norm"), "--set", "spatial_norm=overlap"]
    )
    assert res.exit_code == 2 and "spatial_norm" in res.output
    # The metric preset keeps the pseudo depths' shape and supervises the pose with their tracks:
    # finetuning without --pseudo is refused, and so it is without the shape term (weight 0).
    res = CliRunner().invoke(
        main,
        [
            "train",
            "--stage",
            "finetune",
            "--manifests",
            str(surround_scene),
            "--run",
            str(tmp_path / "metric"),
            "--preset",
            "metric",
        ],
    )
    assert (
        res.exit_code == 2
        and "finetune_pseudo_weight" in res.output
        and "needs the pseudo" in res.output
    )
    res = CliRunner().invoke(
        main,
        [
            "train",
            "--stage",
            "finetune",
            "--manifests",
            str(surround_scene),
            "--run",
            str(tmp_path / "metric"),
            "--preset",
            "metric",
            "--set",
            "finetune_pseudo_weight=0",
        ],
    )
    assert (
        res.exit_code == 2 and "track_weight" in res.output and "needs pseudo depths" in res.output
    )
    res = CliRunner().invoke(
        main, args + ["--run", str(tmp_path / "set"), "--set", "model.cvt_depth"]
    )
    assert res.exit_code == 2 and "--set" in res.output and "FIELD=VALUE" in res.output
    res = CliRunner().invoke(
        main, args + ["--run", str(tmp_path / "set"), "--set", "model.encoder_depth=50"]
    )
    assert res.exit_code == 2 and "--set" in res.output and "encoder_depth" in res.output
    assert not (tmp_path / "set").exists()


def test_a_run_config_is_the_preset_then_the_file_then_set_then_the_options(tmp_path):
    """--preset, --config and --set combine (issue 32): the metric preset with ResNet-18 needs no
    hand-written TrainConfig; depth_train.config.PRESETS is the CLI's own table."""
    import click

    import cli
    from depth_train import commands
    from depth_train.config import PRESETS, TrainConfig

    assert commands.TRAIN is PRESETS and PRESETS["recipe"] == TrainConfig()
    (tmp_path / "cfg.json").write_text(json.dumps({"lr": 2e-4, "model": {"cvt_depth": 2}}))
    cfg = commands.compose_train_config(
        preset="metric",
        config_file=tmp_path / "cfg.json",
        sets=("model.encoder_depth=18", "model.pose_encoder_depth=18", "lr=3e-4", "device=cuda:1"),
    )
    # the preset's
    assert cfg.track_weight == PRESETS["metric"].track_weight and cfg.finetune_pseudo_shape
    assert cfg.model.cvt_depth == 2  # the file's
    assert (cfg.lr, cfg.model.encoder_depth, cfg.model.pose_encoder_depth, cfg.device) == (
        3e-4,
        18,
        18,
        "cuda:1",
    )
    # a nested field set alone keeps its siblings
    assert cfg.model.height == PRESETS["metric"].model.height
    seen = {}

    # the train options on a command that only configures
    @cli.main.command("probe-config", hidden=True)
    @commands._train_options
    @click.pass_context
    def probe(ctx, **_):
        seen["cfg"] = cli.configure(ctx, {"cfg": cfg})["cfg"]

    try:
        res = CliRunner().invoke(
            cli.main, ["probe-config", "--encoder-depth", "34", "--lr", "1e-3"]
        )
    finally:
        cli.main.commands.pop("probe-config")
    assert res.exit_code == 0, res.output
    assert (
        seen["cfg"].model.encoder_depth,
        seen["cfg"].model.pose_encoder_depth,
        seen["cfg"].lr,
    ) == (34, 34, 1e-3)
    assert seen["cfg"].model.cvt_depth == 2


def test_collectives_use_the_device_of_their_backend():
    from depth_train.distributed import Distributed

    assert Distributed(
        rank=1, world_size=2, local_rank=1, backend="nccl"
    ).collective_device == torch.device("cuda", 1)
    assert Distributed(
        rank=1, world_size=2, local_rank=1, backend="gloo"
    ).collective_device == torch.device("cpu")


def test_finetuning_can_keep_the_pseudo_depth_term(surround_scene, surround_pseudo, tmp_path):
    """--finetune-pseudo-weight W adds W x the same pseudo-depth L1 that pretraining uses to the
    finetuning loss (and nothing else changes); it needs --pseudo."""
    cfg = TrainConfig(
        stage="finetune", epochs=1, model=SMALL, jitter=0.0, finetune_pseudo_weight=0.5
    )
    trainer = Trainer(cfg, [surround_scene], pseudo_dir=surround_pseudo, run=tmp_path / "a")
    batch = {k: v[None] for k, v in trainer.data[0].items()}
    with torch.no_grad():
        losses = trainer.compute_losses(trainer.process_batch(batch))
        pretrain = Trainer(
            TrainConfig(stage="pretrain", epochs=1, model=SMALL, jitter=0.0),
            [surround_scene],
            pseudo_dir=surround_pseudo,
            run=tmp_path / "b",
        )
        pretrain.model.load_state_dict(trainer.model.state_dict())
        reference = pretrain.compute_losses(pretrain.process_batch(batch))
    assert float(losses["pseudo"]) > 0
    # the pretraining term, as it is
    torch.testing.assert_close(losses["pseudo"], reference["pseudo"])
    expected = (
        losses["temporal"] + losses["smooth"] + 0.075 * losses["spatial"] + 0.5 * losses["pseudo"]
    )
    torch.testing.assert_close(losses["total"], expected)
    plain = Trainer(
        TrainConfig(stage="finetune", epochs=1, model=SMALL),
        [surround_scene],
        pseudo_dir=surround_pseudo,
        run=tmp_path / "c",
    )
    assert "pseudo" not in plain.compute_losses(plain.process_batch(batch))
    with pytest.raises(InputError, match="finetune_pseudo_weight"):
        Trainer(cfg, [surround_scene], pseudo_dir=None, run=tmp_path / "d")


def _pseudo_terms(scene, pseudo, run, batches, **fields) -> list[float]:
    """The finetuning's kept pseudo-depth term on each batch (sample 0 of the scene's data when a
    batch is None), for a fresh network of TrainConfig(fields) in eval mode (seeded: the same
    weights for every call)."""
    cfg = TrainConfig(stage="finetune", epochs=1, model=SMALL, jitter=0.0, **fields)
    trainer = Trainer(cfg, [scene], pseudo_dir=pseudo, run=run)
    trainer.model.eval()
    with torch.no_grad():
        return [float(trainer.compute_losses(trainer.process_batch(b))["pseudo"]) for b in batches]


@pytest.fixture()
def pseudo_batch(surround_scene, surround_pseudo, tmp_path) -> dict:
    """Sample 0 of the surround scene with its pseudo points, as a batch of one."""
    trainer = Trainer(
        TrainConfig(stage="pretrain", epochs=1, model=SMALL),
        [surround_scene],
        pseudo_dir=surround_pseudo,
        run=tmp_path / "data",
    )
    return {k: v[None] for k, v in trainer.data[0].items()}


def _first_point_per_image(batch: dict) -> torch.Tensor:
    """(1, N, P) bool: each image's first real pseudo point."""
    keep = batch["pseudo_weight"] > 0
    first = keep & (keep.cumsum(-1) == 1)
    assert first.any(-1).sum() >= 2
    return first


def _weighted_is_one_point(scene, pseudo, batch, weighted_batch, run, **weighting) -> None:
    """The pseudo-depth term of `weighted_batch` under the weighting fields equals the plain
    term of `batch` with only each image's first point kept, and differs from the mean of all
    its points (so the check can fail)."""
    first = _first_point_per_image(batch)
    (weighted,) = _pseudo_terms(
        scene, pseudo, run / "a", [weighted_batch], finetune_pseudo_weight=0.1, **weighting
    )
    only = batch | {"pseudo_weight": first.float()}
    alone, everyone = _pseudo_terms(
        scene, pseudo, run / "b", [only, batch], finetune_pseudo_weight=0.1
    )
    assert weighted == pytest.approx(alone, rel=1e-4)
    assert abs(alone - everyone) > 1e-3 * everyone


def test_sigma_weighting_weights_each_pseudo_point_by_its_confidence(
    surround_scene, surround_pseudo, pseudo_batch, tmp_path
):
    """sigma_weighting: the pseudo-depth term is each image's 1/sigma-weighted mean. With every
    sigma but one point's per image made huge, the term is that point's error alone: what the
    unweighted term gives when only that point is kept."""
    first = _first_point_per_image(pseudo_batch)
    sharp = pseudo_batch | {"pseudo_sigma": torch.where(first, 0.05, 1e9)}
    _weighted_is_one_point(
        surround_scene, surround_pseudo, pseudo_batch, sharp, tmp_path, sigma_weighting=True
    )


def test_inlier_weighting_weights_each_pseudo_point_by_its_inlier_prob(
    surround_scene, surround_pseudo, pseudo_batch, tmp_path
):
    """inlier_weighting: the cache's inlier_prob reaches the batch, and the pseudo-depth term
    weights each point by it. With every point but one per image doubted (inlier_prob 0), the
    term is that point's error alone."""
    read = pseudo_batch["pseudo_inlier"][pseudo_batch["pseudo_weight"] > 0]
    assert torch.all((read > 0) & (read <= 1)) and torch.any(read < 1)  # read from the cache
    doubted = pseudo_batch | {"pseudo_inlier": _first_point_per_image(pseudo_batch).float()}
    _weighted_is_one_point(
        surround_scene, surround_pseudo, pseudo_batch, doubted, tmp_path, inlier_weighting=True
    )


def test_finetuning_can_keep_only_the_shape_of_the_pseudo_depths(
    surround_scene, surround_pseudo, pseudo_batch, tmp_path
):
    """finetune_pseudo_shape: the kept term ignores each image's scale (the pseudo depths doubled
    leave it as it is, where the metric term changes)."""
    doubled = pseudo_batch | {"pseudo_depth": pseudo_batch["pseudo_depth"] * 2}
    shape = _pseudo_terms(
        surround_scene,
        surround_pseudo,
        tmp_path / "a",
        [pseudo_batch, doubled],
        finetune_pseudo_weight=0.5,
        finetune_pseudo_shape=True,
    )
    metric = _pseudo_terms(
        surround_scene,
        surround_pseudo,
        tmp_path / "b",
        [pseudo_batch, doubled],
        finetune_pseudo_weight=0.5,
    )
    assert shape[0] > 0
    assert shape[1] == pytest.approx(shape[0], rel=1e-4)
    assert abs(metric[1] - metric[0]) > 0.1 * metric[0]


def test_a_new_network_takes_the_rigs_number_of_cameras_and_training_shows_itself(
    surround_scene, tmp_path
):
    """A two-camera rig trains a two-view network (ModelConfig.num_views defaults to six); rigs
    of different sizes in one run are refused. The same run's TensorBoard events hold the losses
    and the scale diagnostics every log_every steps and the views' disparity each epoch, and
    RUN/history.png plots the epochs (issue 32)."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from conftest import write_variant

    def two_cameras(doc):
        keep = doc["ring"][:2]
        doc.update(ring=keep, ring_closed=False, cameras={c: doc["cameras"][c] for c in keep})
        for fr in doc["frames"]:
            fr["images"] = {c: fr["images"][c] for c in keep}
            fr["depth"] = {c: fr["depth"][c] for c in keep}

    pair = write_variant(surround_scene, tmp_path, two_cameras, "pair.json")
    cfg = TrainConfig(stage="finetune", epochs=2, model=SMALL, tensorboard=True, log_every=1)
    Trainer(cfg, [pair], pseudo_dir=None, run=tmp_path / "r").train(progress=False)
    assert json.loads((tmp_path / "r" / "config.json").read_text())["model"]["num_views"] == 2
    events = EventAccumulator(str(tmp_path / "r" / "tensorboard"))
    events.Reload()
    tags = events.Tags()
    assert {"loss/total", "loss/spatial", "scale/translation_ratio"} <= set(tags["scalars"])
    assert [e.step for e in events.Scalars("loss/total")] == [0, 1]  # one sample: a step an epoch
    assert "depth/disparity" in tags["images"]
    try:  # history.png needs the viz extra (matplotlib); without it the run has none
        import matplotlib  # noqa: F401

        assert (tmp_path / "r" / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    except ImportError:
        assert not (tmp_path / "r" / "history.png").exists()
    with pytest.raises(ValueError, match="log_every"):
        TrainConfig(log_every=0)
    with pytest.raises(InputError, match="rings of 2, 6 cameras"):
        Trainer(cfg, [pair, surround_scene], pseudo_dir=None, run=tmp_path / "both")
