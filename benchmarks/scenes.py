"""The scenes and helpers the benchmark scripts share: rendered rigs with known errors, the
shared real scenes, and the rotation-error measures. Scripts import them from here (the
benchmarks folder is a script's first sys.path entry); none imports another script.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common import REPO
from sfm_pseudo.cache import calibration_path, pseudo_depth_path
from sfm_pseudo.config import EXTRACT_PRESETS as EXTRACT
from sfm_pseudo.config import TRIANGULATE_PRESETS as TRIANGULATE
from sfm_pseudo.geometry import rotation_matrices
from sfm_pseudo.manifest import load_manifest
from sfm_pseudo.run import RunOptions, run_stage
from sfm_pseudo.synthetic import SURROUND, Miscalibration, make_synthetic, read_truth, stereo_rig

RIGS = {
    "ring": (SURROUND, True),
    "partial ring": (SURROUND[:5], False),
    "stereo 0.3 m": (stereo_rig(0.3), False),
    "stereo 0.5 m": (stereo_rig(0.5), False),
}


NOISY = dict(noise=2.0, gain=0.2)


# the opt-in of the stereo pitch rows: its depth-neutral part moves the depths 3-4 noise sigma
TOLERANT = 5.0


# rig, frames, error (degrees, axis or None = random), miscalibration seed base, paper gamma
SCENES = [
    ("ring", 4, None, 1, 1.0),
    ("ring", 4, (0.3, None), 1, 1.0),
    ("ring", 1, None, 1, 1.0),
    ("ring", 1, (0.3, None), 1, 1.0),
    ("ring", 1, (1.5, None), 2, 10.0),
    ("partial ring", 1, None, 1, 1.0),
    ("partial ring", 1, (0.3, None), 3, 1.0),
    ("stereo 0.3 m", 1, None, 1, 1.0),
    ("stereo 0.3 m", 1, (0.2, (1.0, 0.0, 0.0)), 4, 1.0),
    ("stereo 0.5 m", 1, None, 1, 1.0),
    ("stereo 0.5 m", 1, (0.2, (1.0, 0.0, 0.0)), 4, 1.0),
]


def name_of(rig: str, frames: int, error) -> str:
    what = "clean" if error is None else f"{error[0]:g} deg{' pitch' if error[1] else ''}"
    return f"{rig}, {frames} frame{'s' if frames > 1 else ''}, {what}"


def scenes(streets: list[int], seeds: list[int]) -> list[dict]:
    out = []
    for street in streets:
        for rig, frames, error, base, gamma in SCENES:
            for seed in seeds if error else seeds[:1]:
                mc = (
                    None
                    if error is None
                    else Miscalibration(
                        rotation_deg=error[0], axis=error[1], seed=base + seed - 1, **NOISY
                    )
                )
                out.append(
                    {
                        "street": street,
                        "rig": rig,
                        "frames": frames,
                        "error": error,
                        "seed": seed,
                        "miscalib": mc,
                        "paper_gamma": gamma,
                        "scene": name_of(rig, frames, error),
                    }
                )
    return out


def rotation_errors(manifest: Path, out: Path) -> dict[str, list]:
    """Rotation errors per camera, degrees, against the truth: `abs_err_deg` and `free_err_deg`
    (gauge-free: after the best common rotation of the rig) of calibration.json's
    T_rig_from_cam; `common_err_deg`, that common rotation as a rotation vector in the rig
    frame (roll about x forward, pitch about y left, yaw about z up); `abs_err_but_roll_deg`,
    the absolute error once the common roll is taken out (the direction a straight drive
    does not measure and no depth depends on: colmap_rig.md); and
    `candidate_free_err_deg`, the gauge-free error of its correction `rotvec` applied to the
    given calibration whether or not the no-harm rule applied it."""
    m = load_manifest(manifest, check_images=False)
    doc = json.loads(calibration_path(out, m.scene).read_text())
    true = true_rotations(manifest)
    applied = [np.array(doc["cameras"][n]["T_rig_from_cam"])[:3, :3] for n in m.ring]
    R = rotation_matrices(np.array([doc["cameras"][n]["rotvec"] for n in m.ring]))
    candidate = [m.cameras[n].rig_from_cam[:3, :3] @ R[c] for c, n in enumerate(m.ring)]
    absolute, free, common = rotation_error_parts(true, applied)
    roll = Rotation.from_rotvec([np.radians(common[0]), 0.0, 0.0]).as_matrix()
    but_roll = rotation_error_parts(true, [roll.T @ e for e in applied])[0]
    return {
        "abs_err_deg": absolute.tolist(),
        "abs_err_but_roll_deg": but_roll.tolist(),
        "free_err_deg": free.tolist(),
        "common_err_deg": common.tolist(),
        "candidate_free_err_deg": rotation_error_parts(true, candidate)[1].tolist(),
    }


def true_rotations(manifest: Path) -> list[np.ndarray]:
    """The rendered rig's true T_rig_from_cam rotations (3, 3) in ring order."""
    truth = read_truth(manifest)["T_rig_from_cam"]
    return [np.array(truth[n])[:3, :3] for n in load_manifest(manifest, check_images=False).ring]


def rotation_error_parts(true: list, est: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(absolute (C,), gauge-free (C,), the common error's rotation vector (3,)), degrees."""
    absolute = np.array(
        [np.degrees(Rotation.from_matrix(t.T @ e).magnitude()) for t, e in zip(true, est)]
    )
    G = Rotation.from_matrix([t @ e.T for t, e in zip(true, est)]).mean().as_matrix()
    free = np.array(
        [np.degrees(Rotation.from_matrix(t.T @ G @ e).magnitude()) for t, e in zip(true, est)]
    )
    return absolute, free, np.degrees(Rotation.from_matrix(G).inv().as_rotvec())


def make_scene(root: Path, s: dict, size) -> Path:
    """Render one of scenes()'s rows into root: its manifest."""
    rig, closed = RIGS[s["rig"]]
    return make_synthetic(
        root,
        frames=s["frames"],
        size=size,
        seed=s["street"],
        miscalib=s["miscalib"],
        rig=rig,
        ring_closed=closed,
    )


def only_matches(folder: str, names: list[str]) -> list[str]:
    """shutil.copytree's ignore: every file of a scene's folder but matches.h5."""
    return [n for n in names if n != "matches.h5" and not os.path.isdir(os.path.join(folder, n))]


def label(r: dict) -> str:
    return f"{r['scene']}, street {r['street']}" + (f", seed {r['seed']}" if r["error"] else "")


def manifests(realdata: Path, tmp: Path, scenes: list[str]) -> dict[str, tuple[Path, float]]:
    """name -> (manifest, the paper recipe's gamma)."""
    out = {}
    if "ddad" in scenes:
        out["DDAD scene_02 (3 frames, moving)"] = (
            REPO / "data_manifests" / "ddad_sample" / "scene_02.json",
            1.0,
        )
    if "ddad-frames" in scenes:
        out.update(single_frames(REPO / "data_manifests" / "ddad_sample" / "scene_02.json", tmp))
    if "pandaset" in scenes:
        from sfm_pseudo.adapters.pandaset import convert_pandaset

        (path,) = convert_pandaset(realdata / "pandaset_002_head", tmp / "manifests")
        out["PandaSet 002 frames 00-09 (standing)"] = (path, 10.0)
    return out


def single_frames(manifest: Path, tmp: Path) -> dict[str, tuple[Path, float]]:
    """One manifest per frame of a scene, in tmp (its image_root made absolute)."""
    doc = json.loads(manifest.read_text())
    root = load_manifest(manifest, check_images=False).image_root
    out = {}
    for k, frame in enumerate(doc["frames"]):
        path = tmp / "manifests" / f"{doc['scene']}_frame{k}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        one = dict(doc, scene=f"{doc['scene']}_frame{k}", image_root=str(root), frames=[frame])
        path.write_text(json.dumps(one))
        out[f"DDAD {doc['scene']} frame {k} alone (1 frame)"] = (path, 1.0)
    return out


def miscalibrated_ring(folder: Path, *, seed: int, street: int) -> Path:
    """The benchmark's scene: the surround ring over 4 frames of street `street`, each camera
    turned by 0.3 deg (draw `seed`); its manifest."""
    mc = Miscalibration(rotation_deg=0.3, seed=seed, noise=2.0, gain=0.2)
    return make_synthetic(folder, frames=4, seed=street, rig=SURROUND, miscalib=mc)


def training_scenes(
    work: Path, frames: int, train_streets: list[int], held_out: list[int]
) -> tuple[list[Path], Path, list[Path]]:
    """Training manifests with their pseudo depths, and the held-out manifests (each made once
    per --work folder)."""

    def street(folder: Path, frames: int, seed: int) -> Path:
        done = folder / "manifest.json"
        return (
            done if done.is_file() else make_synthetic(folder, cameras=6, frames=frames, seed=seed)
        )

    train = [street(work / f"train{s}_f{frames}", frames, s) for s in train_streets]
    held = [street(work / f"held{s}", 4, s) for s in held_out]
    # skipped when made, so that seeds started side by side on one --work do not meet at the
    # stages' folder lock
    pseudo = work / "pseudo"
    if not all(pseudo_depth_path(pseudo, load_manifest(t).scene).is_file() for t in train):
        for stage, cfg in (
            ("extract-matches", EXTRACT["overlap"]),
            ("triangulate", TRIANGULATE["default"]),
        ):
            outcome = run_stage(stage, train, pseudo, cfg, RunOptions(progress=False))
            assert not outcome.failed, [r.error for r in outcome.failed]
    return train, pseudo, held
