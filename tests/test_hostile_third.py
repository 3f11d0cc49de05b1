"""The third hostile round (issue 48): no pickle runs code, every verb under one ownership rule,
lenses, masks and values checked at the door.

A test per class of finding, not per instance; each failed on the code at the start of the
issue.
"""

from __future__ import annotations

import gzip
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from sfm_pseudo.errors import InputError


class _Payload:
    """Unpickling this writes `target`: what a crafted file would do with os.system."""

    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (exec, (f"open({str(self.target)!r}, 'w').write('ran')",))


# --- no pickle runs code ------------------------------------------------------------------


def test_a_crafted_checkpoint_does_not_run_its_code(tmp_path):
    """predict, evaluate and train --init load checkpoints through load_checkpoint."""
    from depth_train.checkpoints import load_checkpoint

    pwned = tmp_path / "pwned"
    ckpt = tmp_path / "evil.pt"
    torch.save({"model": {}, "config": {}, "epoch": 1, "x": _Payload(pwned)}, ckpt)
    with pytest.raises(InputError, match="evil.pt") as info:
        load_checkpoint(ckpt)
    assert not pwned.exists(), "the checkpoint's pickle ran code"
    assert "not a readable checkpoint" in str(info.value)


def test_a_crafted_pandaset_sweep_does_not_run_its_code_and_a_real_one_reads(tmp_path):
    pd = pytest.importorskip("pandas")
    from sfm_pseudo.adapters.pandaset import _write_points

    pwned = tmp_path / "pwned"
    evil = tmp_path / "00.pkl.gz"
    with gzip.open(evil, "wb") as f:
        pickle.dump({"x": _Payload(pwned)}, f)
    with pytest.raises(InputError, match="00.pkl.gz"):
        _write_points(evil, tmp_path / "00.npy")
    assert not pwned.exists() and not (tmp_path / "00.npy").exists()
    # What the installed pandas writes for a sweep (PandaSet's columns) is read, values intact.
    rng = np.random.default_rng(0)
    frame = pd.DataFrame(rng.normal(size=(50, 6)), columns=["x", "y", "z", "i", "t", "d"])
    good = tmp_path / "01.pkl.gz"
    frame.to_pickle(good)
    _write_points(good, tmp_path / "01.npy")
    np.testing.assert_array_equal(
        np.load(tmp_path / "01.npy"), frame[["x", "y", "z"]].to_numpy(np.float32)
    )


# --- every verb under one ownership rule --------------------------------------------------


def _invoke(*args):
    from click.testing import CliRunner

    from cli import main

    return CliRunner().invoke(main, [str(a) for a in args])


def _checkpoint(path: Path, *, scale: float = 1.0) -> Path:
    from conftest import small_model
    from depth_train.config import TrainConfig
    from depth_train.networks import SurroundDepthModel

    torch.manual_seed(0)
    state = SurroundDepthModel(small_model()).state_dict()
    for v in state.values():
        if v.is_floating_point():
            v.mul_(scale)
    cfg = TrainConfig(stage="pretrain", model=small_model()).to_dict()
    torch.save({"model": state, "epoch": 1, "config": cfg}, path)
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _checkpoint(tmp_path_factory.mktemp("ckpt") / "model.pt")


def test_evaluate_replaces_neither_its_inputs_nor_a_users_file(
    surround_scene, checkpoint, tmp_path
):
    """evaluate --out overwrote any file, even the manifest it had just read."""
    from test_hostile import _refused

    from conftest import write_variant

    manifest = write_variant(surround_scene, tmp_path, lambda d: None, "scene.json")
    before = manifest.read_bytes()
    _refused(tmp_path, "evaluate", "--checkpoint", checkpoint, "--manifests", manifest,
             "--out", manifest, needle="input")  # fmt: skip
    mine = tmp_path / "mine.json"
    mine.write_text("a user's notes")
    _refused(tmp_path, "evaluate", "--checkpoint", checkpoint, "--manifests", manifest,
             "--out", mine, needle="mine.json")  # fmt: skip
    assert manifest.read_bytes() == before and mine.read_text() == "a user's notes"


def test_a_refused_predict_leaves_no_ledger_entry_and_a_later_run_no_stale_cloud(
    surround_scene, checkpoint, tmp_path
):
    """predict marked its targets pending before its checks (a lens manifest, OUT/<scene> a
    file), and a later run without --ply left the first run's surround.ply beside its
    depths."""
    import json

    from conftest import write_variant
    from sfm_pseudo.owned import LEDGER

    out = tmp_path / "out"
    lens = write_variant(
        surround_scene,
        tmp_path,
        lambda d: d["cameras"][d["ring"][0]].update(
            distortion={"model": "SIMPLE_RADIAL", "coeffs": [0.01]}
        ),
        "lens.json",
    )
    res = _invoke("predict", lens, "--checkpoint", checkpoint, "--out", out)
    assert res.exit_code == 2 and "distortion" in res.output, res.output
    assert not (out / LEDGER).exists()
    res = _invoke("predict", lens, "--checkpoint", checkpoint, "--out", tmp_path)
    assert res.exit_code == 2 and "holds this run's input" in res.output, res.output
    scene = json.loads(surround_scene.read_text())["scene"]
    out.mkdir()
    (out / scene).write_text("a file where predict makes a folder")
    res = _invoke("predict", surround_scene, "--checkpoint", checkpoint, "--out", out)
    assert res.exit_code == 2 and "where this command writes a folder" in res.output, res.output
    assert not (out / LEDGER).exists()
    (out / scene).unlink()
    one = write_variant(surround_scene, tmp_path, lambda d: d.update(frames=d["frames"][:1]))
    assert _invoke("predict", one, "--checkpoint", checkpoint, "--out", out, "--ply").exit_code == 0
    (ply,) = out.rglob("surround.ply")
    assert _invoke("predict", one, "--checkpoint", checkpoint, "--out", out).exit_code == 0
    assert not ply.exists()
    # a user's cloud at that name is theirs: refused with --ply, kept without it
    ply.write_bytes(b"mine")
    res = _invoke("predict", one, "--checkpoint", checkpoint, "--out", out, "--ply")
    assert res.exit_code == 2 and "surround.ply" in res.output
    assert _invoke("predict", one, "--checkpoint", checkpoint, "--out", out).exit_code == 0
    assert ply.read_bytes() == b"mine"


def test_predict_refuses_non_finite_depth_naming_the_checkpoint(surround_scene, tmp_path):
    """Finite but huge weights gave all-NaN depth maps, written with exit 0."""
    from conftest import write_variant

    huge = _checkpoint(tmp_path / "huge.pt", scale=1e30)
    one = write_variant(surround_scene, tmp_path, lambda d: d.update(frames=d["frames"][:1]))
    res = _invoke("predict", one, "--checkpoint", huge, "--out", tmp_path / "out")
    assert res.exit_code == 2 and "huge.pt" in res.output and "NaN" in res.output, res.output
    assert not list((tmp_path / "out").rglob("*.npy"))


@pytest.mark.parametrize("kind", ["fifo", "folder", "garbage"])
def test_a_ledger_that_is_not_the_tools_is_named_and_never_waited_on(pair_scene, tmp_path, kind):
    """predict blocked forever on a FIFO ledger; a corrupt or folder ledger gave errors that
    named a temporary file, or refused the tool's own files."""
    import os
    import signal

    from sfm_pseudo.owned import LEDGER, check_replaceable

    ledger = tmp_path / LEDGER
    {"fifo": lambda: os.mkfifo(ledger), "folder": ledger.mkdir, "garbage": ledger.write_text}[kind](
        *(["{not json"] if kind == "garbage" else [])
    )
    signal.signal(signal.SIGALRM, lambda *a: pytest.fail("the ledger was waited on"))
    signal.alarm(10)
    try:
        with pytest.raises(InputError, match=LEDGER):
            check_replaceable([tmp_path / "a.json"], tmp_path)
    finally:
        signal.alarm(0)


def test_keep_checkpoints_removes_only_the_epochs_this_run_saved(tmp_path):
    """A foreign epoch_1000.pt counted as the newest: the run's real newest epoch and a user's
    epoch_000.pt were deleted."""
    from types import SimpleNamespace

    from depth_train.train import Trainer
    from sfm_pseudo import owned

    for epoch in (1, 2, 3):  # what save() writes and records
        for ext in ("pt", "json"):
            (tmp_path / f"epoch_{epoch:03d}.{ext}").write_text(f"ours {epoch}")
        owned.record([tmp_path / f"epoch_{epoch:03d}.{e}" for e in ("pt", "json")], tmp_path)
    for name in ("epoch_1000.pt", "epoch_000.pt", "epoch_000.json"):
        (tmp_path / name).write_text("a user's")
    Trainer._prune(SimpleNamespace(cfg=SimpleNamespace(keep_checkpoints=1)), tmp_path)
    left = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert left == ["epoch_000.json", "epoch_000.pt", "epoch_003.json", "epoch_003.pt",
                    "epoch_1000.pt"]  # fmt: skip


def test_the_sweep_removes_only_temporaries_the_tool_made(tmp_path):
    """It deleted a user's hidden file and a whole user folder whose names match the pattern."""
    from sfm_pseudo.atomic import is_temporary, new_temporary, remove_temporaries

    ours = new_temporary(tmp_path / "matches.h5")  # what a killed write leaves
    theirs = tmp_path / ".notes.sfm-pseudo-abcdefgh.tmp"
    theirs.write_text("mine")
    folder = tmp_path / ".colmap.sfm-pseudo-abcdefgh.tmp"
    (folder / "sub").mkdir(parents=True)
    assert is_temporary(theirs) and is_temporary(folder)
    assert remove_temporaries(tmp_path) == 1
    assert not ours.exists() and theirs.read_text() == "mine" and (folder / "sub").is_dir()


def _lens_scene(tmp_path: Path, **kw) -> Path:
    from sfm_pseudo.synthetic import make_synthetic

    return make_synthetic(
        tmp_path / "lens", cameras=2, frames=1, size=(96, 64),
        distortion=("OPENCV", (-0.05, 0.0, 0.0, 0.0)), **kw,
    )  # fmt: skip


def test_undistort_writes_neither_over_its_inputs_nor_before_its_checks(tmp_path):
    """undistort overwrote the lens manifest (--out its parent), replaced the pipeline's
    caches (--pseudo OUT --out OUT), and wrote 43 files before 'no pseudo depths'."""
    import json

    from test_hostile import _refused

    manifest = _lens_scene(tmp_path)
    scene = json.loads(manifest.read_text())["scene"]
    parent = tmp_path / "views_parent"
    (parent / scene).mkdir(parents=True)
    doc = json.loads(manifest.read_text())
    doc["image_root"] = str(manifest.parent)
    (parent / scene / "manifest.json").write_text(json.dumps(doc))
    _refused(tmp_path, "undistort", parent / scene / "manifest.json", "--out", parent,
             needle="input")  # fmt: skip
    out = tmp_path / "out"
    (out / scene).mkdir(parents=True)
    (out / scene / "pseudo_depth.h5").write_bytes(b"the pipeline's")
    _refused(tmp_path, "undistort", manifest, "--pseudo", out, "--out", out, needle="input")
    (out / scene / "pseudo_depth.h5").unlink()
    _refused(tmp_path, "undistort", manifest, "--pseudo", out, "--out", tmp_path / "v",
             needle="no pseudo depths")  # fmt: skip
    # a user's file among the views is refused, not replaced
    assert _invoke("undistort", manifest, "--out", tmp_path / "v").exit_code == 0
    view = next((tmp_path / "v" / scene / "views").glob("*.png"))
    view.write_bytes(b"mine")
    _refused(tmp_path, "undistort", manifest, "--out", tmp_path / "v", needle=view.name)


def test_a_frame_named_mask_leaves_the_masks_masks(tmp_path):
    """views/mask_<camera>.png was both the mask and the image of a frame named 'mask'."""
    import json

    import cv2

    from sfm_pseudo.manifest import load_manifest
    from sfm_pseudo.undistort import undistort

    manifest = _lens_scene(tmp_path)
    doc = json.loads(manifest.read_text())
    doc["frames"][0]["id"] = "mask"
    manifest.write_text(json.dumps(doc))
    views = load_manifest(undistort(manifest, None, tmp_path / "v"))
    for cam in views.cameras.values():
        mask = cv2.imread(str(cam.mask), cv2.IMREAD_UNCHANGED)
        assert mask.ndim == 2 and set(np.unique(mask)) <= {0, 255}
        assert read_rgb(views.frames[0].images[cam.name]).ndim == 3


def read_rgb(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_a_second_writer_of_a_synthetic_scene_is_refused_with_the_holders_pid(tmp_path):
    """Two make-synthetic runs into one folder mixed their scenes, and both exited 0."""
    import os

    from sfm_pseudo.lock import output_lock

    with output_lock(tmp_path / "lens", "make-synthetic"):
        with pytest.raises(InputError, match=f"pid {os.getpid()}"):
            _lens_scene(tmp_path)
    assert not (tmp_path / "lens" / "manifest.json").exists()


# --- lenses, masks, manifests checked at the door -----------------------------------------


@pytest.mark.parametrize(
    "model, bad, good",
    [
        ("OPENCV", (0.0, 0.0, 3.0, 3.0), (0.0, 0.0, 0.01, 0.01)),  # tangential terms fold
        ("OPENCV", (0.0, 0.0, 0.3, 0.3), (-0.05, 0.0, 0.003, 0.003)),
        ("SIMPLE_RADIAL", (1e308,), (-0.05,)),  # overflows
        ("MEI", (-2.0, 0.0, 0.0, 0.0, 0.0), (0.8, -0.1, 0.0, 0.0, 0.0)),  # no valid ray
    ],
)
def test_a_lens_is_checked_with_its_full_model_over_the_image(model, bad, good):
    """The fold check ignored tangential terms, 1e308 passed, and MEI xi = -2 masked all."""
    from sfm_pseudo.camera_models import check_lens

    K = np.array([[500.0, 0, 320], [0, 500, 192], [0, 0, 1]])
    assert check_lens(model, np.array(bad), K, 640, 384)
    assert check_lens(model, np.array(good), K, 640, 384) is None  # a lens of the same family


@pytest.mark.parametrize(
    "distortion, field",
    [
        ({"model": "OPENCV", "coeffs": [-0.05, 0, 0, 0], "k3": 0.1}, "distortion.k3"),
        ({"model": "SIMPLE_RADIAL", "coeffs": [10**400]}, "distortion.coeffs"),
        ({"model": "OPENCV", "coeffs": [0, 0, 3, 3]}, "distortion.coeffs"),
    ],
)
def test_a_manifests_lens_is_refused_by_field(pair_scene, tmp_path, distortion, field):
    """An unknown key was ignored, a big integer raised OverflowError."""
    from conftest import write_variant
    from sfm_pseudo.manifest import load_manifest

    def edit(doc):
        doc["cameras"][doc["ring"][0]]["distortion"] = distortion

    bad = write_variant(pair_scene, tmp_path, edit)
    with pytest.raises(InputError, match=field.replace(".", r"\.")):
        load_manifest(bad, check_images=False)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--hfov", "250"], "hfov 250"),
        (["--hfov", "179.5"], "field of view"),
        (["--distortion", "MEI:1e6,0,0,0,0"], "field of view"),
        (["--distortion", "OPENCV:1_0,0,0,0"], "numbers separated by commas"),
        (["--distortion", "OPENCV:0,0,3,3"], "folds or overflows"),
    ],
)
def test_make_synthetic_writes_only_what_its_own_loader_takes(tmp_path, args, needle):
    """--hfov 250 raised ValueError; --hfov 179.5 and MEI:1e6 wrote manifests every other verb
    refuses; 1_0 parsed as 10."""
    from click.testing import CliRunner

    from cli import main

    res = CliRunner().invoke(main, ["make-synthetic", str(tmp_path / "s"), *args])
    assert res.exit_code == 2 and needle in res.output, res.output
    assert isinstance(res.exception, SystemExit) and not (tmp_path / "s").exists()


def _masked(pair_scene: Path, tmp_path: Path, mask: np.ndarray | bytes) -> Path:
    import cv2

    from conftest import write_variant

    path = tmp_path / "mask.png"
    if isinstance(mask, bytes):
        path.write_bytes(mask)
    else:
        cv2.imwrite(str(path), mask)

    def edit(doc):
        doc["cameras"][doc["ring"][0]]["mask"] = str(path)

    return write_variant(pair_scene, tmp_path, edit)


@pytest.mark.parametrize(
    "kind, needle",
    [
        ("zero_one", "0/1 mask"),
        ("rgb", "3-channel"),
        ("all_zero", "masks every pixel"),
        ("wrong_size", "declares"),
        ("not_an_image", "not"),
        ("sixteen_bit", "uint16"),
    ],
)
def test_a_mask_is_an_8_bit_0_255_image_of_the_cameras_size(pair_scene, tmp_path, kind, needle):
    """A 0/1, RGB or all-zero mask was accepted and masked the whole camera."""
    from sfm_pseudo.manifest import load_manifest

    cam = next(iter(load_manifest(pair_scene).cameras.values()))
    h, w = cam.height, cam.width
    ok = np.full((h, w), 255, np.uint8)
    ok[-10:] = 0
    mask = {
        "zero_one": (ok // 255),
        "rgb": np.dstack([ok, ok, ok]),
        "all_zero": ok * 0,
        "wrong_size": ok[:-1],
        "not_an_image": b"not a png",
        "sixteen_bit": ok.astype(np.uint16) * 257,
    }[kind]
    with pytest.raises(InputError, match="mask") as info:
        load_manifest(_masked(pair_scene, tmp_path, mask))
    assert needle in str(info.value)
    load_manifest(_masked(pair_scene, tmp_path, ok))  # the good one loads


def test_convert_ddad_refuses_a_missing_an_ambiguous_or_a_bad_mask(realdata, tmp_path):
    """A camera without a mask was dropped silently, two names for one were resolved silently,
    and masks of the wrong size passed convert and failed later."""
    import cv2

    from sfm_pseudo.adapters.ddad import convert_ddad

    names = ["CAMERA_01", "CAMERA_05", "CAMERA_06", "CAMERA_07", "CAMERA_08", "CAMERA_09"]
    good = np.full((1216, 1936), 255, np.uint8)

    def folder(name, masks):
        path = tmp_path / name
        path.mkdir()
        for file, img in masks.items():
            cv2.imwrite(str(path / file), img)
        return path

    full = {f"{n}.png": good for n in names}
    cases = {
        "missing": ({k: v for k, v in full.items() if "CAMERA_09" not in k}, "no mask"),
        "ambiguous": ({**full, "09.png": good}, "two masks"),
        "small": ({**full, "CAMERA_09.png": good[:100, :100]}, "camera is"),
    }
    for case, (masks, needle) in cases.items():
        with pytest.raises(InputError, match=needle):
            convert_ddad(realdata / "scene_02", tmp_path / f"out_{case}", masks=folder(case, masks))
        assert not list((tmp_path / f"out_{case}").glob("*.json"))


def test_every_ring_camera_has_an_image_in_every_frame(surround_scene, tmp_path):
    """A frame missing one ring camera's image passed the manifest check, and predict, evaluate
    and train failed with KeyError."""
    from conftest import write_variant
    from sfm_pseudo.manifest import load_manifest

    def edit(doc):
        doc["frames"][1]["images"].pop(doc["ring"][2])

    with pytest.raises(InputError, match=r"frames\[1\]\.images\.") as info:
        load_manifest(write_variant(surround_scene, tmp_path, edit))
    assert "missing" in str(info.value)


def test_export_colmap_refuses_a_lens_colmap_has_not_by_field(tmp_path):
    """export-colmap on an MEI manifest raised ValueError."""
    from test_hostile import _refused

    from sfm_pseudo.synthetic import make_synthetic

    manifest = make_synthetic(
        tmp_path / "mei", cameras=2, frames=1, size=(96, 64),
        distortion=("MEI", (0.8, 0.0, 0.0, 0.0, 0.0)),
    )  # fmt: skip
    _refused(tmp_path, "export-colmap", manifest, "--out", tmp_path / "out", needle="MEI")


# --- --set and --config meet the options' checks ------------------------------------------


@pytest.mark.parametrize(
    "verb, item, needle",
    [
        ("extract-matches", "sift.max_features=-1", "max_features"),
        ("extract-matches", "match.flann_above=-5", "flann_above"),
        ("calibrate", "seed=-1", "seed"),
        ("calibrate", "max_tracks=0", "max_tracks"),
        ("calibrate", "loss_scales=[1e999]", "loss_scales"),
        ("triangulate", "calibration.seed=4294967296", "seed"),
    ],
)
def test_set_meets_the_range_its_option_has(pair_scene, tmp_path, verb, item, needle):
    """--set sift.max_features=-1 passed where --max-features -1 was refused; calibration.seed,
    max_tracks and an infinite loss_scales failed late inside numpy or scipy."""
    from test_hostile import _refused

    _refused(tmp_path, verb, pair_scene, "--out", tmp_path / "out", "--set", item, needle=needle)


def test_a_tuple_field_of_any_length_takes_any_length():
    """calibrate --set loss_scales=[4,2,1] said 'expected tuple of 2 values' for a
    tuple[float, ...] field; a fixed-length field keeps its length."""
    import dataclasses

    from sfm_pseudo.config import CalibrateConfig
    from sfm_pseudo.options import apply_assignments

    cfg = apply_assignments(CalibrateConfig(), {"loss_scales": [4, 2, 1]})
    assert cfg.loss_scales == (4.0, 2.0, 1.0)

    @dataclasses.dataclass(frozen=True)
    class Fixed:
        size: tuple[int, int] = (640, 384)

    assert apply_assignments(Fixed(), {"size": [320, 192]}).size == (320, 192)
    with pytest.raises(ValueError, match="2 values"):
        apply_assignments(Fixed(), {"size": [1, 2, 3]})


def test_a_config_file_with_a_key_twice_is_refused_naming_it(surround_scene, tmp_path):
    """A duplicate key in a --config JSON was accepted, the last one winning."""
    from test_hostile import _refused

    config = tmp_path / "c.json"
    config.write_text('{"lr": 1e-4, "epochs": 2, "lr": 5e-4}')
    _refused(tmp_path, "train", "--stage", "pretrain", "--manifests", surround_scene,
             "--run", tmp_path / "run", "--config", config, needle="lr")  # fmt: skip


def test_num_views_set_by_the_user_is_never_replaced(surround_scene, surround_pseudo, tmp_path):
    """--set model.num_views=4 on a six-camera rig was silently replaced by 6."""
    from test_hostile import _refused

    _refused(tmp_path, "train", "--stage", "pretrain", "--manifests", surround_scene,
             "--pseudo", surround_pseudo, "--run", tmp_path / "run",
             "--set", "model.num_views=4", needle="num_views")  # fmt: skip


# --- messages: the file and the field, exit 2 up front ------------------------------------


def _pandaset_copy(tmp_path: Path, edit) -> Path:
    """The shared PandaSet sequence as links, with edit(folder) changing some files of it."""
    from conftest import shared_folder

    src = shared_folder("pandaset_002_head")
    dst = tmp_path / "002"
    for path in src.rglob("*"):
        if path.is_file():
            (dst / path.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (dst / path.relative_to(src)).symlink_to(path)
    edit(dst)
    return dst


def _replace(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


def test_convert_pandaset_names_its_source_and_writes_nothing_it_refuses(tmp_path):
    """SRC a file exited 1; a NaN fx was blamed on the output manifest after the LiDAR files
    were written; a bad sweep left .npy files outside the ledger, so a rerun was refused."""
    import json

    pytest.importorskip("pandas")
    from sfm_pseudo.adapters.pandaset import convert_pandaset

    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(InputError, match="not a folder"):
        convert_pandaset(tmp_path / "file", tmp_path / "out")

    def nan_fx(seq):
        intr = seq / "camera" / "back_camera" / "intrinsics.json"
        doc = json.loads(intr.read_text())
        _replace(intr, json.dumps({**doc, "fx": float("nan")}).encode())

    with pytest.raises(InputError, match=r"intrinsics\.json: fx"):
        convert_pandaset(_pandaset_copy(tmp_path / "a", nan_fx), tmp_path / "out")
    assert not (tmp_path / "out").exists()
    seq = _pandaset_copy(tmp_path / "b", lambda s: None)
    sweep = seq / "lidar" / "05.pkl.gz"
    good = sweep.readlink()
    _replace(sweep, b"not a pickle")
    with pytest.raises(InputError, match="05.pkl.gz"):
        convert_pandaset(seq, tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.json"))  # no manifest without its LiDAR
    sweep.unlink()
    sweep.symlink_to(good)
    (manifest,) = convert_pandaset(seq, tmp_path / "out")  # the first sweeps are the tool's
    assert manifest.is_file()


@pytest.mark.parametrize("kind", ["history.png", "tensorboard", "checkpoints"])
def test_train_refuses_what_is_in_the_way_of_its_outputs_before_training(
    surround_scene, surround_pseudo, tmp_path, kind
):
    """An unwritable checkpoints/, a history.png that is a folder or a tensorboard that is a file
    failed after the training."""
    from test_hostile import _refused

    run = tmp_path / "run"
    if kind == "history.png":
        (run / "history.png").mkdir(parents=True)
    else:
        run.mkdir()
        (run / kind).write_text("a file")
    (run / "config.json").write_text('{"stage": "pretrain", "model": {}}')  # a run folder
    _refused(tmp_path, "train", "--stage", "pretrain", "--manifests", surround_scene,
             "--pseudo", surround_pseudo, "--run", run, "--epochs", "1", "--set",
             "tensorboard=true", needle=kind)  # fmt: skip


def test_a_bad_option_is_blamed_on_itself_alone(surround_scene, tmp_path):
    """A bad --size was blamed on three options at once."""
    from test_hostile import _refused

    err = _refused(tmp_path, "train", "--stage", "pretrain", "--manifests", surround_scene,
                   "--run", tmp_path / "run", "--epochs", "3", "--lr", "1e-4",
                   "--size", "32x64")  # fmt: skip
    assert "--size" in err and "--lr" not in err and "--epochs" not in err


def test_a_full_disk_in_predict_says_so_naming_the_file(surround_scene, checkpoint, tmp_path):
    """A full disk in predict said "[Errno None] None"."""
    from conftest import small_tmpfs, write_variant

    with small_tmpfs(tmp_path / "small", "size=96k") as small:
        one = write_variant(surround_scene, tmp_path, lambda d: d.update(frames=d["frames"][:1]))
        res = _invoke("predict", one, "--checkpoint", checkpoint, "--out", small / "p")
        assert res.exit_code == 1 and "No space left on device" in res.output, res.output
        assert ".npy" in res.output and "None" not in res.output
        assert not [p for p in small.rglob("*") if p.name.endswith(".tmp")]


def test_every_config_checks_its_own_fields():
    """EvalConfig had no __post_init__, though config.py says each config checks its own
    fields (issue 51): --set window_radius=-1 reached the scorer."""
    from sfm_pseudo.config import EvalConfig

    for bad in ({"window_radius": -1}, {"max_depth": float("nan")}, {"max_depth": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            EvalConfig(**bad)
    assert EvalConfig(window_radius=0, max_depth=80.0).window_radius == 0


def test_the_library_names_fields_and_the_command_line_its_flags(surround_scene, tmp_path):
    """30 CLI flag strings lived in 9 library modules (issue 51): the library now names the
    config field or keyword, and the CLI says the option that sets it."""
    from test_hostile import _refused

    from depth_train.distributed import check_device
    from sfm_pseudo.run import run_stage

    with pytest.raises(InputError) as info:
        check_device("bogus")
    assert info.value.file == "device"
    with pytest.raises(InputError) as info:
        run_stage("triangulate", [surround_scene], tmp_path / "o", None, chunk_frames=2)
    assert info.value.file == "chunk_frames"
    err = _refused(tmp_path, "train", "--stage", "finetune", "--manifests", surround_scene,
                   "--run", tmp_path / "run", "--device", "bogus")  # fmt: skip
    assert err.startswith("error: --device: bogus")
    err = _refused(tmp_path, "extract-matches", surround_scene, "--out", tmp_path / "o",
                   "--backend", "dask", "--scheduler", "tcp://127.0.0.1:1")  # fmt: skip
    assert err.startswith("error: --scheduler: tcp://127.0.0.1:1")


def test_the_ledger_appends_a_line_a_file_and_reads_its_old_format(tmp_path):
    """make-synthetic and predict record each file as it is written: the ledger grows by one
    line a file (it was rewritten whole each time, O(files^2) over a long run); an @1 ledger of
    an earlier release is still read and kept."""
    import json

    from sfm_pseudo.owned import LEDGER, owned, read_ledger, record, remove

    (tmp_path / "old.json").write_text("mine once")
    old = {"old.json": __import__("hashlib").sha256(b"mine once").hexdigest()}
    (tmp_path / LEDGER).write_text(json.dumps({"format": "sfm-pseudo/ledger@1", "files": old}))
    assert read_ledger(tmp_path) == old
    for k in range(3):
        (tmp_path / f"{k}.npy").write_bytes(bytes([k]))
        before = (tmp_path / LEDGER).read_text()
        record([tmp_path / f"{k}.npy"], tmp_path)
        after = (tmp_path / LEDGER).read_text()
        assert k == 0 or (after.startswith(before) and after.count("\n") == before.count("\n") + 1)
    assert set(read_ledger(tmp_path)) == {"old.json", "0.npy", "1.npy", "2.npy"}
    (tmp_path / "1.npy").write_bytes(b"edited")  # no longer the tool's: neither owned nor removed
    mine = set(owned(list(tmp_path.glob("*.npy")), tmp_path))
    assert mine == {tmp_path / "0.npy", tmp_path / "2.npy"}
    assert remove([tmp_path / "0.npy", tmp_path / "1.npy"], tmp_path) == [tmp_path / "0.npy"]
    assert (tmp_path / "1.npy").read_bytes() == b"edited" and "0.npy" not in read_ledger(tmp_path)
