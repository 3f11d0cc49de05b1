"""The second hostile round (issue 31), its first two classes: the tool deletes or replaces only
what it wrote, and every reader of a cache or calibration file checks it (format, scene,
manifest hash, value ranges) whichever command reads it.

Each test is one finding of the review; each failed on the code before the fix.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from test_hostile import _refused

from cli import main
from sfm_pseudo.manifest import load_manifest


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture
def pseudo_copy(surround_pseudo, tmp_path) -> Path:
    """A writable copy of the surround scene's output folder (matches, calibration, pseudo
    depths)."""
    dst = tmp_path / "out"
    shutil.copytree(surround_pseudo, dst)
    return dst


def _scene(manifest: Path) -> str:
    return load_manifest(manifest, check_images=False).scene


# --- data loss: only what the tool wrote ------------------------------------------------------


def test_export_colmap_keeps_a_users_colmap_folder(surround_scene, pseudo_copy, tmp_path):
    """It removed OUT/<scene>/colmap/ whole, the user's database.db and sparse/ with it."""
    user = pseudo_copy / _scene(surround_scene) / "colmap"
    (user / "sparse" / "0").mkdir(parents=True)
    (user / "database.db").write_text("x")
    _refused(
        tmp_path,
        "export-colmap",
        surround_scene,
        "--out",
        pseudo_copy,
        needle="not written by export-colmap",
    )
    assert (user / "database.db").read_text() == "x" and (user / "sparse" / "0").is_dir()


def test_export_colmap_replaces_its_own_model_only_while_nobody_added_to_it(
    surround_scene, pseudo_copy
):
    model = pseudo_copy / _scene(surround_scene) / "colmap"
    assert _run("export-colmap", surround_scene, "--out", pseudo_copy).exit_code == 0
    first = {p.name for p in model.iterdir()}
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= first
    # ours: replaced
    assert _run("export-colmap", surround_scene, "--out", pseudo_copy).exit_code == 0
    assert {p.name for p in model.iterdir()} == first and not list(model.parent.glob(".colmap*"))
    (model / "notes.txt").write_text("mine")
    res = _run("export-colmap", surround_scene, "--out", pseudo_copy)
    assert res.exit_code == 2 and (model / "notes.txt").read_text() == "mine"


def test_train_refuses_a_folder_that_is_not_a_run(surround_scene, tmp_path):
    """It wrote the folder's config.json over, then crashed on the folder's history.json."""
    run = tmp_path / "project"
    run.mkdir()
    (run / "config.json").write_text('{"my": "settings"}')
    (run / "history.json").write_text('"notes"')
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        surround_scene,
        "--run",
        run,
        "--size",
        "96x64",
        "--epochs",
        "1",
        needle="not a training run",
    )
    assert (run / "config.json").read_text() == '{"my": "settings"}'


def test_a_run_with_a_damaged_history_is_named(surround_scene, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"stage": "finetune", "model": {}}))
    (run / "history.json").write_text("[{")
    _refused(
        tmp_path,
        "train",
        "--stage",
        "finetune",
        "--manifests",
        surround_scene,
        "--run",
        run,
        "--size",
        "96x64",
        "--epochs",
        "1",
        needle="history.json",
    )


def test_the_temporary_sweep_removes_only_the_tools_temporaries(pair_scene, tmp_path):
    """It deleted every OUT/*/.*.tmp: a user's .draft.tmp too."""
    from sfm_pseudo.atomic import is_temporary, new_temporary

    out = tmp_path / "out"
    (out / "proj").mkdir(parents=True)
    (out / "proj" / ".draft.tmp").write_text("mine")
    (out / "proj" / ".matches.h5.x.tmp").write_text("an older release's name: not recognised, kept")
    ours = new_temporary(out / "proj" / "matches.h5")  # a write that kill -9 interrupted
    ours.write_text("partial")
    assert is_temporary(ours) and not is_temporary(out / "proj" / ".draft.tmp")
    assert _run("extract-matches", pair_scene, "--out", out).exit_code == 0
    assert (out / "proj" / ".draft.tmp").read_text() == "mine" and (
        out / "proj" / ".matches.h5.x.tmp"
    ).exists()
    assert not ours.exists()


def test_files_of_the_tools_names_that_it_did_not_write_are_kept(pair_scene, tmp_path):
    """A cache or report name is the tool's, but a file there that is not its own (no
    sfm-pseudo `format`, or a report of no stage) is refused, not replaced."""
    out = tmp_path / "out"
    (out / _scene(pair_scene)).mkdir(parents=True)
    (out / _scene(pair_scene) / "matches.h5").write_text("my notes")
    res = _run("extract-matches", pair_scene, "--out", out)
    assert res.exit_code == 1 and "is not a file sfm-pseudo wrote" in res.output
    assert (out / _scene(pair_scene) / "matches.h5").read_text() == "my notes"
    (out / "triangulate_report.json").write_text('{"mine": 1}')
    _refused(tmp_path, "triangulate", pair_scene, "--out", out, needle="not a report of this stage")
    assert (out / "triangulate_report.json").read_text() == '{"mine": 1}'


def test_convert_replaces_only_its_own_unedited_manifests(tmp_path):
    """convert run twice replaced a hand-edited OUT/<scene>.json (write_manifests is what every
    adapter writes through)."""
    from sfm_pseudo.adapters.common import write_manifests
    from sfm_pseudo.errors import InputError
    from sfm_pseudo.manifest_doc import manifest_dict

    out = tmp_path / "manifests"
    cam = {
        "width": 64,
        "height": 48,
        "K": np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]),
        "T_rig_from_cam": np.eye(4),
    }
    doc = manifest_dict(
        dataset="d",
        scene="s1",
        cameras={"A": cam, "B": cam},
        ring=["A", "B"],
        frames=[{"id": "0", "images": {"A": "a.png", "B": "b.png"}}],
    )
    (path,), _ = write_manifests(out, [doc], tmp_path / "src.json")
    write_manifests(out, [doc], tmp_path / "src.json")  # unchanged: a rerun is fine
    # ours, unedited: replaced
    write_manifests(out, [{**doc, "dataset": "d2"}], tmp_path / "src.json")
    assert json.loads(path.read_text())["dataset"] == "d2"
    path.write_text(path.read_text().replace('"d2"', '"hand-edited"'))
    with pytest.raises(InputError, match="edited since"):
        write_manifests(out, [doc], tmp_path / "src.json")
    assert json.loads(path.read_text())["dataset"] == "hand-edited"
    write_manifests(out, [doc], tmp_path / "src.json", overwrite=True)
    assert json.loads(path.read_text())["dataset"] == "d"
    (out / "s2.json").write_text("a user's file")
    with pytest.raises(InputError, match="s2.json"):
        write_manifests(out, [doc, {**doc, "scene": "s2"}], tmp_path / "src.json")
    assert (out / "s2.json").read_text() == "a user's file" and json.loads(path.read_text())[
        "dataset"
    ] == "d"


def test_convert_ddad_twice_keeps_a_hand_edited_manifest(realdata, tmp_path):
    out = tmp_path / "m"
    assert _run("convert", "ddad", realdata, out).exit_code == 0
    path = sorted(out.glob("*.json"))[0]
    path.write_text(path.read_text().replace('"dataset": "ddad"', '"dataset": "mine"'))
    _refused(tmp_path, "convert", "ddad", realdata, out, needle=path.name)
    assert '"dataset": "mine"' in path.read_text()
    assert _run("convert", "ddad", realdata, out, "--overwrite").exit_code == 0
    assert '"dataset": "mine"' not in path.read_text()


def test_make_synthetic_keeps_a_users_manifest(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "manifest.json").write_text("mine")
    _refused(
        tmp_path, "make-synthetic", out, "--size", "64x48", "--frames", "1", needle="manifest.json"
    )
    assert (out / "manifest.json").read_text() == "mine"
    assert (
        _run("make-synthetic", out, "--size", "64x48", "--frames", "1", "--overwrite").exit_code
        == 0
    )
    # its own
    assert (
        _run("make-synthetic", out, "--size", "64x48", "--frames", "1", "--seed", "3").exit_code
        == 0
    )


def test_an_interrupted_make_synthetic_can_be_run_again(tmp_path, monkeypatch):
    from sfm_pseudo import synthetic

    render, calls = synthetic.render, []

    def interrupted(*args, **kw):
        calls.append(1)
        if len(calls) > 3:
            raise KeyboardInterrupt
        return render(*args, **kw)

    monkeypatch.setattr(synthetic, "render", interrupted)
    with pytest.raises(KeyboardInterrupt):
        synthetic.make_synthetic(tmp_path / "s", cameras=2, frames=2, size=(64, 48))
    assert list((tmp_path / "s").rglob("*.png")) and not (tmp_path / "s" / "manifest.json").exists()
    monkeypatch.setattr(synthetic, "render", render)
    synthetic.make_synthetic(tmp_path / "s", cameras=2, frames=2, size=(64, 48))
    assert load_manifest(tmp_path / "s" / "manifest.json").frames


# --- silent wrong results: one reader that checks everything ----------------------------------


def test_export_colmap_refuses_another_scenes_or_a_stale_cache(
    surround_scene, pair_scene, pseudo_copy, tmp_path
):
    """It never checked manifest_sha256: another scene's pseudo_depth.h5 exited 0 with a model."""
    pair_dir = pseudo_copy / _scene(pair_scene)
    pair_dir.mkdir()
    shutil.copy(
        pseudo_copy / _scene(surround_scene) / "pseudo_depth.h5", pair_dir / "pseudo_depth.h5"
    )
    _refused(tmp_path, "export-colmap", pair_scene, "--out", pseudo_copy, needle="scene")
    edited = tmp_path / "edited.json"
    doc = json.loads(surround_scene.read_text())
    doc["image_root"] = str(surround_scene.parent)
    edited.write_text(json.dumps(doc))
    _refused(tmp_path, "export-colmap", edited, "--out", pseudo_copy, needle="manifest_sha256")


def _forged_calibration(path: Path, **changes) -> None:
    doc = json.loads(path.read_text())
    doc["applied"] = True
    for name in doc["cameras"]:
        doc["cameras"][name]["rotvec"] = [0.0, 0.0, 0.0]
    doc.update(changes)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize(
    "forge,needle",
    [
        (lambda doc: {"scene": "another_scene"}, "scene"),
        (lambda doc: {"manifest_sha256": "0" * 64}, "manifest_sha256"),
        (
            lambda doc: {
                "cameras": {n: {**c, "rotvec": [0.6, 0.0, 0.0]} for n, c in doc["cameras"].items()}
            },
            "over the 3 deg bound",
        ),
    ],
)
def test_train_and_export_refuse_a_calibration_that_is_not_this_scenes(
    surround_scene, pseudo_copy, tmp_path, forge, needle
):
    """train and export-colmap used any calibration.json: another scene's, a zero hash, 34 deg."""
    cal = pseudo_copy / _scene(surround_scene) / "calibration.json"
    _forged_calibration(cal, **forge(json.loads(cal.read_text())))
    _refused(
        tmp_path,
        "train",
        "--stage",
        "pretrain",
        "--manifests",
        surround_scene,
        "--pseudo",
        pseudo_copy,
        "--run",
        tmp_path / "run",
        "--size",
        "96x64",
        "--epochs",
        "1",
        needle=needle,
    )
    _refused(tmp_path, "export-colmap", surround_scene, "--out", pseudo_copy, needle=needle)


def _damage(cache: Path, edit) -> None:
    with h5py.File(cache, "r+") as f:
        key = next(
            k for k in f if isinstance(f[k], h5py.Group) for c in f[k] if len(f[k][c]["uv"]) > 0
        )
        grp = f[key][next(c for c in f[key] if len(f[key][c]["uv"]) > 0)]
        edit(grp)


def _replace(name, value):
    def edit(grp):
        data = value(grp[name][()])
        del grp[name]
        grp.create_dataset(name, data=data)

    return edit


DAMAGE = [
    ("nan depths", _replace("depth", lambda d: np.full_like(d, np.nan)), "not finite and positive"),
    ("negative depths", _replace("depth", lambda d: -d), "not finite and positive"),
    ("uv at 1e9", _replace("uv", lambda uv: uv + 1e9), "outside"),
    ("inf sigma", _replace("sigma", lambda s: s * np.inf), "sigma"),
    ("string depths", _replace("depth", lambda d: np.array([b"x"] * len(d))), "numeric"),
    ("short depth", _replace("depth", lambda d: d[:-1]), "rows for"),
    ("uv of 3 columns", _replace("uv", lambda uv: np.c_[uv, uv[:, :1]]), "(N, 2)"),
    ("no uv", lambda grp: grp.__delitem__("uv"), "uv: missing"),
]


@pytest.mark.parametrize("name,edit,needle", DAMAGE, ids=[d[0] for d in DAMAGE])
def test_damaged_pseudo_depths_are_refused_by_every_reader(
    surround_scene, pseudo_copy, tmp_path, name, edit, needle
):
    """NaN, negative or far-off points trained to exit 0 (`pseudo nan` in the history), and
    export-colmap gave tracebacks on uv (N, 3), string depths, a missing uv or a short depth."""
    cache = pseudo_copy / _scene(surround_scene) / "pseudo_depth.h5"
    _damage(cache, edit)
    _refused(
        tmp_path,
        "train",
        "--stage",
        "pretrain",
        "--manifests",
        surround_scene,
        "--pseudo",
        pseudo_copy,
        "--run",
        tmp_path / "run",
        "--size",
        "96x64",
        "--epochs",
        "1",
        needle=needle,
    )
    _refused(tmp_path, "export-colmap", surround_scene, "--out", pseudo_copy, needle=needle)


def test_evaluate_pseudo_fails_the_scene_on_nan_depths(surround_scene, pseudo_copy):
    """It printed null metrics and exited 0."""
    _damage(
        pseudo_copy / _scene(surround_scene) / "pseudo_depth.h5",
        _replace("depth", lambda d: np.full_like(d, np.nan)),
    )
    res = _run("evaluate-pseudo", surround_scene, "--out", pseudo_copy, "--no-pictures")
    assert res.exit_code == 1 and "not finite and positive" in res.output
    report = json.loads((pseudo_copy / "evaluate_pseudo_report.json").read_text())
    assert "depth" in report["scenes"][0]["error"]


def test_a_16_bit_png_of_12_bit_data_is_read_at_its_bit_depth(tmp_path):
    """It decoded near-black (OpenCV keeps the top 8 of 16 bits): 105 -> 1 keypoints."""
    import cv2

    from sfm_pseudo.images import read_image

    rng = np.random.default_rng(0)
    img8 = cv2.GaussianBlur(rng.integers(0, 256, (96, 128)).astype(np.uint8), (5, 5), 1.5)
    cv2.imwrite(str(tmp_path / "a8.png"), img8)
    cv2.imwrite(str(tmp_path / "a12.png"), (img8.astype(np.int32) * 4095 // 255).astype(np.uint16))
    a8, a12 = (
        read_image(tmp_path / "a8.png", grayscale=True),
        read_image(tmp_path / "a12.png", grayscale=True),
    )
    assert np.abs(a8.astype(int) - a12.astype(int)).max() <= 1  # the same picture, not 16x darker
    sift = cv2.SIFT_create()
    n8, n12 = len(sift.detect(a8)), len(sift.detect(a12))
    assert n8 > 20 and abs(n12 - n8) <= 0.1 * n8
    assert read_image(tmp_path / "a12.png").shape == (96, 128, 3)


@pytest.mark.parametrize("dtype", ["bool", "complex64", "int8", "float16", "<U2"])
def test_ground_truth_of_another_dtype_is_refused_up_front(pair_scene, tmp_path, dtype):
    """bool GT scored as 1 m; complex, int8 and float16 passed too; a string dtype failed late."""
    scene = tmp_path / "scene"
    shutil.copytree(pair_scene.parent, scene)
    doc = json.loads((scene / "manifest.json").read_text())
    cam, rel = next(iter(doc["frames"][0]["depth"].items()))
    depth = np.load(scene / rel)
    np.save(scene / rel, depth.astype(dtype) if dtype != "<U2" else np.full(depth.shape, "ab"))
    error = _refused(
        tmp_path,
        "evaluate-pseudo",
        scene / "manifest.json",
        "--out",
        tmp_path / "out",
        needle=f"frames[0].depth.{cam}",
    )
    assert "float32 or float64" in error
