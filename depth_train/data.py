"""SurroundDataset: manifests + pseudo_depth.h5 caches -> training samples of all N cameras.

A sample is frame t of one scene:

- the N images resized to the training size (intrinsics scaled with the pixel-centre
  convention), and the same cameras at t-1 and t+1 (frames without both are not targets);
- occlusion masks, the extrinsics, and the spatial relative poses to the ring neighbours of
  the manifest's pairs (`neighbours` (N, 2), `nbr_valid` (N, 2): an end camera of an open
  chain has one neighbour; its other side points at itself and is not valid);
- how far each camera travelled to t-1 and t+1 (`travel` (2, N), metres, from the world
  poses; NaN without them);
- the sparse pseudo depths of every image, uv rescaled, padded to a fixed count with weight 0,
  with each point's track id (`pseudo_track`, -1 without one) and where the same camera sees
  its track at t-1 and t+1 (`track_uv` (N, 2, P, 2), `track_weight` (N, 2, P)): the temporal
  correspondences of points of known metric depth, for the track loss.

Where the pseudo-depth folder holds the scene's calibration.json (the calibrate stage) and its
correction was applied, the refined camera rotations are used for the extrinsics, the spatial
poses and the joint pose network, as they were for the pseudo depths. HDF5 files are opened
lazily, one handle per worker process, so the dataset is safe with DataLoader workers; decoded
images are kept in a bounded per-process cache (`DataConfig.image_cache`).

Colour jitter (the recipe's: with probability `jitter`, once per sample and identically for
every view and time) changes only `images_aug`, `prev_aug`, `next_aug`, the networks' input;
the photometric losses compare the clean `images`, `prev`, `next`. `prev_from_cam` and
`next_from_cam` (N, 4, 4) are the true source_from_target motions of each camera from the
world poses (`gt_pose_valid` False without them), for oracle runs and diagnostics.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import torch

from sfm_pseudo.cache import (
    PSEUDO_DEPTH_FORMAT,
    check_pseudo_depth,
    open_cache,
    pseudo_depth_path,
)
from sfm_pseudo.errors import InputError
from sfm_pseudo.geometry import relative_pose, scale_intrinsics
from sfm_pseudo.images import read_image, read_mask
from sfm_pseudo.manifest import Manifest, load_manifest


@dataclass(frozen=True)
class DataConfig:
    height: int = 192
    width: int = 320
    max_points: int = 2000  # pseudo points per image (a deterministic subsample when more)
    jitter: float = 0.0  # probability of a colour jitter of the network input of a sample
    min_angle: float = 0.0  # drop pseudo points below this triangulation angle (degrees)
    max_reproj: float | None = None  # ... or above this reprojection error (px)
    # decoded, resized images kept per process (uint8; each is read 3x an epoch)
    image_cache: int = 1024


def require_pinhole(m: Manifest) -> None:
    """InputError naming the camera whose lens is not a pinhole: the networks and their losses
    take pinhole images (the pipeline works through lenses; training does not yet)."""
    for name in m.ring:
        if not m.cameras[name].lens.is_pinhole:
            raise InputError(
                m.file,
                f"cameras.{name}.distortion",
                f"{m.cameras[name].lens.model}: depth_train takes pinhole images; make "
                "pinhole views with `sfm-pseudo undistort MANIFEST --pseudo OUT --out VIEWS` "
                "and train, evaluate or predict on those",
            )


class SurroundDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        manifests: list[str | Path],
        *,
        pseudo_dir: str | Path | None = None,
        cfg: DataConfig = DataConfig(),
        seed: int = 0,
        calibration_dir: str | Path | None = None,
    ):
        self.cfg, self.seed = cfg, seed
        self.epoch = 0  # set by the trainer: augmentation is drawn per (seed, epoch, sample)
        self.scenes: list[Manifest] = [load_manifest(p, check_images=False) for p in manifests]
        for m in self.scenes:
            require_pinhole(m)
        self.pseudo = [
            None if pseudo_dir is None else pseudo_depth_path(pseudo_dir, m.scene)
            for m in self.scenes
        ]
        for m, path in zip(self.scenes, self.pseudo):
            if path is not None:
                # fail early, with the file named
                with open_cache(path, PSEUDO_DEPTH_FORMAT, manifest=m) as f:
                    # every value checked once here, not in an epoch's step
                    check_pseudo_depth(f, m)
        cal_dir = calibration_dir if calibration_dir is not None else pseudo_dir
        # (N, 3, 3) per scene, ring order
        self.rotations = [_scene_rotations(m, cal_dir) for m in self.scenes]
        # Targets: frames with a previous and a next frame.
        self.index = [
            (s, t) for s, m in enumerate(self.scenes) for t in range(1, len(m.frames) - 1)
        ]
        self._handles: dict[int, h5py.File] = {}
        # LRU, at most cfg.image_cache
        self._images: OrderedDict[Path, torch.Tensor] = OrderedDict()

    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self):  # DataLoader workers open their own HDF5 handles
        state = self.__dict__.copy()
        state["_handles"], state["_images"] = {}, OrderedDict()
        return state

    def _image(self, path: Path) -> torch.Tensor:
        """network_input(path) through the LRU: PNG decoding dominates a small model's step."""
        img = self._images.pop(path, None)
        if img is None:
            img = network_image(path, self.cfg.width, self.cfg.height)
        if self.cfg.image_cache > 0:
            self._images[path] = img  # (re)inserted last: the most recently used
            if len(self._images) > self.cfg.image_cache:
                self._images.popitem(last=False)
        return img.float() / 255.0

    def _h5(self, s: int) -> h5py.File | None:
        if self.pseudo[s] is None:
            return None
        if s not in self._handles:
            self._handles[s] = h5py.File(self.pseudo[s], "r")
        return self._handles[s]

    def has_track_partners(self) -> bool:
        """Whether some scene's pseudo depths hold temporal correspondences (a track seen by the
        same camera at t and t-1 or t+1), read from the caches only; the track loss needs them."""
        firsts = {s: t for s, t in reversed(self.index)}  # each scene's first target frame
        for s, t in firsts.items():
            if self.pseudo[s] is None:
                continue
            m = self.scenes[s]
            cams = [m.cameras[c] for c in m.ring]
            track = self._points(self._h5(s), m.frames[t].id, cams)["pseudo_track"]
            if self._track_partners(self._h5(s), m, t, cams, track)["track_weight"].any():
                return True
        return False

    def median_pseudo_depth(self, focal_scale: float | None, reference_width: int) -> float | None:
        """Median over the target frames' pseudo points (as training reads them) of depth /
        (fx' / focal_scale): the depth the network's disparity head must output, before focal
        scaling, to sit at the pseudo depths; None without pseudo points. fx' is the focal
        length at a reference_width wide input; focal_scale None: no focal scaling."""
        depths = []
        for s, t in self.index:
            if self.pseudo[s] is None:
                continue
            m = self.scenes[s]
            cams = [m.cameras[c] for c in m.ring]
            points = self._points(self._h5(s), m.frames[t].id, cams)
            factor = (
                np.ones((len(cams), 1))
                if focal_scale is None
                else np.array([[c.K[0, 0] * reference_width / c.width / focal_scale] for c in cams])
            )
            depths.append(
                (points["pseudo_depth"].numpy() / factor)[points["pseudo_weight"].numpy() > 0]
            )
        depth = np.concatenate(depths) if depths else np.zeros(0)
        return float(np.median(depth)) if depth.size else None

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s, t = self.index[i]
        m = self.scenes[s]
        cams = [m.cameras[c] for c in m.ring]
        H, W = self.cfg.height, self.cfg.width
        jitter = self._jitter(i)
        frames = {"images": m.frames[t], "prev": m.frames[t - 1], "next": m.frames[t + 1]}
        sample = {
            k: torch.stack([self._image(fr.images[c.name]) for c in cams])
            for k, fr in frames.items()
        }
        for k in frames:
            sample[f"{k}_aug"] = sample[k] if jitter is None else _jittered(sample[k], jitter)
        sample["K"] = torch.tensor(
            np.stack([scale_intrinsics(c.K, W / c.width, H / c.height) for c in cams]),
            dtype=torch.float32,
        )
        R = self.rotations[s]
        rig_from_cam = np.stack([_rotated(c.rig_from_cam, R[k]) for k, c in enumerate(cams)])
        sample["rig_from_cam"] = torch.tensor(rig_from_cam, dtype=torch.float32)
        nbrs, valid = ring_neighbours(m)
        frame = m.frames[t]
        world = [
            _rotated(frame.world_from_camera(c), R[k])
            if frame.world_from_camera(c) is not None
            else rig_from_cam[k]
            for k, c in enumerate(cams)
        ]
        sample["neighbours"] = torch.tensor(nbrs)
        sample["nbr_valid"] = torch.tensor(valid)
        sample["nbr_from_cam"] = torch.tensor(
            np.stack(
                [[relative_pose(world[k], world[j]) for j in nbrs[k]] for k in range(len(cams))]
            ),
            dtype=torch.float32,
        )
        sample["masks"] = torch.stack([self._mask(c) for c in cams])
        sample["travel"] = torch.tensor(
            [[self._travel(frame, frames[k], c) for c in cams] for k in ("prev", "next")],
            dtype=torch.float32,
        )
        sample.update(self._true_motion(m, t, cams, R))
        if self.pseudo[s] is not None:
            sample.update(self._points(self._h5(s), frame.id, cams))
            sample.update(self._track_partners(self._h5(s), m, t, cams, sample["pseudo_track"]))
        return sample

    @staticmethod
    def _travel(frame, other, cam) -> float:  # the centres: the calibration's rotation leaves them
        """How far the camera moved between the two frames (m, from the world poses; NaN
        without)."""
        a, b = frame.world_from_camera(cam), other.world_from_camera(cam)
        return (
            float("nan") if a is None or b is None else float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
        )

    def _jitter(self, i: int) -> np.ndarray | None:
        # new colours every epoch, same on every rank
        rng = np.random.default_rng((self.seed, self.epoch, i))
        if rng.random() >= self.cfg.jitter:
            return None
        # brightness, contrast, colour shift
        return rng.uniform([0.8, 0.8, -0.05], [1.2, 1.2, 0.05])

    @staticmethod
    def _true_motion(m: Manifest, t: int, cams, R: np.ndarray) -> dict[str, torch.Tensor]:
        """source_from_target of each camera to t-1 and t+1 from the world poses (identity and
        gt_pose_valid False where a pose is missing)."""
        out, valid = {}, True
        for key, s in (("prev_from_cam", t - 1), ("next_from_cam", t + 1)):
            poses = []
            for k, c in enumerate(cams):
                a, b = m.frames[t].world_from_camera(c), m.frames[s].world_from_camera(c)
                valid &= a is not None and b is not None
                poses.append(
                    np.eye(4)
                    if a is None or b is None
                    else relative_pose(_rotated(a, R[k]), _rotated(b, R[k]))
                )
            out[key] = torch.tensor(np.stack(poses), dtype=torch.float32)
        out["gt_pose_valid"] = torch.tensor(valid)
        return out

    def _mask(self, cam) -> torch.Tensor:
        if cam.mask is None:
            return torch.ones(1, self.cfg.height, self.cfg.width, dtype=torch.bool)
        mask = read_mask(cam.mask, size=(cam.width, cam.height)).astype(np.uint8)
        small = cv2.resize(mask, (self.cfg.width, self.cfg.height), interpolation=cv2.INTER_NEAREST)
        return torch.from_numpy(small > 0)[None]

    def _points(self, f: h5py.File, frame_id: str, cams) -> dict[str, torch.Tensor]:
        P = self.cfg.max_points
        uv = np.zeros((len(cams), P, 2), np.float32)
        depth = np.zeros((len(cams), P), np.float32)
        sigma = np.ones((len(cams), P), np.float32)
        inlier = np.ones((len(cams), P), np.float32)  # a cache without inlier_prob: no doubt
        weight = np.zeros((len(cams), P), np.float32)
        track = np.full((len(cams), P), -1, np.int64)
        for k, cam in enumerate(cams):
            g = _image_points(f, frame_id, cam.name)
            keep = g["angle"] >= self.cfg.min_angle
            if self.cfg.max_reproj is not None:
                keep &= g["reproj"] <= self.cfg.max_reproj
            idx = np.flatnonzero(keep)
            if len(idx) > P:  # deterministic subsample
                idx = np.sort(
                    np.random.default_rng((self.seed, k, len(idx))).choice(idx, P, replace=False)
                )
            uv[k, : len(idx)] = self._scaled(g["uv"][idx], cam)
            depth[k, : len(idx)] = g["depth"][idx]
            sigma[k, : len(idx)] = g["sigma"][idx]
            weight[k, : len(idx)] = 1.0
            if "inlier_prob" in g:
                inlier[k, : len(idx)] = g["inlier_prob"][idx]
            if "track" in g:
                track[k, : len(idx)] = g["track"][idx]
        return {
            "pseudo_uv": torch.from_numpy(uv),
            "pseudo_depth": torch.from_numpy(depth),
            "pseudo_sigma": torch.from_numpy(sigma),
            "pseudo_inlier": torch.from_numpy(inlier),
            "pseudo_weight": torch.from_numpy(weight),
            "pseudo_track": torch.from_numpy(track),
        }

    def _scaled(self, uv: np.ndarray, cam) -> np.ndarray:
        """Original-image pixels (P, 2) -> training-size pixels (pixel-centre convention)."""
        sx, sy = self.cfg.width / cam.width, self.cfg.height / cam.height
        return np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], 1)

    def _track_partners(
        self, f: h5py.File, m: Manifest, t: int, cams, track: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Where each pseudo point's track is seen by the same camera at t-1 and t+1:
        `track_uv` (N, 2, P, 2) training-size pixels and `track_weight` (N, 2, P), 1 where it is
        (a temporal correspondence whose 3D point the pseudo depth fixes in metres)."""
        N, P = track.shape
        uv = np.zeros((N, 2, P, 2), np.float32)
        weight = np.zeros((N, 2, P), np.float32)
        for side, s in enumerate((t - 1, t + 1)):
            for k, cam in enumerate(cams):
                g = f.get(f"{m.frames[s].id}/{cam.name}")
                if g is None or "track" not in g:
                    continue
                g = _image_points(f, m.frames[s].id, cam.name, ("uv", "track"))
                common, mine_at, theirs_at = np.intersect1d(
                    track[k].numpy(), g["track"], return_indices=True
                )
                # -1: padding or a point without a track; a track has one keypoint per image
                ok = common >= 0
                uv[k, side, mine_at[ok]] = self._scaled(g["uv"][theirs_at[ok]], cam)
                weight[k, side, mine_at[ok]] = 1.0
        return {"track_uv": torch.from_numpy(uv), "track_weight": torch.from_numpy(weight)}


def _image_points(
    f: h5py.File,
    frame_id: str,
    camera: str,
    fields: tuple[str, ...] = ("uv", "depth", "sigma", "angle", "reproj", "track", "inlier_prob"),
) -> dict:
    """One image's point fields, read in a training step: the whole cache was checked once when
    the dataset opened it (cache.check_pseudo_depth), so not again here."""
    g = f[f"{frame_id}/{camera}"]
    return {k: g[k][()] for k in fields if k in g}


def ring_neighbours(m: Manifest) -> tuple[np.ndarray, np.ndarray]:
    """Per ring camera its two spatial neighbours (N, 2) from the manifest's pairs (previous,
    next) and which of them exist (N, 2) bool: an open chain's end cameras have one (the
    missing side points at the camera itself)."""
    n = len(m.ring)
    index = {name: k for k, name in enumerate(m.ring)}
    nbrs = np.tile(np.arange(n)[:, None], (1, 2))
    valid = np.zeros((n, 2), bool)
    for src, dst in m.pairs():
        a, b = index[src], index[dst]
        nbrs[a, 1], valid[a, 1] = b, True
        nbrs[b, 0], valid[b, 0] = a, True
    return nbrs, valid


def _scene_rotations(m: Manifest, cal_dir: str | Path | None) -> np.ndarray:
    """The rotations (N, 3, 3) in ring order that the pseudo depths of cal_dir were made with
    (calibration.file.used_rotations), identity without a folder."""
    from sfm_pseudo.calibration.file import used_rotations

    if cal_dir is not None:
        return used_rotations(Path(cal_dir), m)
    return np.repeat(np.eye(3)[None], len(m.ring), 0)


def _rotated(T: np.ndarray, R: np.ndarray) -> np.ndarray:
    """T [R | 0]: the camera re-oriented about its own centre."""
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = out[:3, :3] @ R
    return out


def _jittered(x: torch.Tensor, jitter: np.ndarray) -> torch.Tensor:
    """Images (..., 3, H, W) with one brightness, contrast and colour shift, clipped to [0, 1]."""
    b, c, shift = (float(v) for v in jitter)
    mean = x.mean()
    return (((x - mean) * c + mean) * b + shift).clamp(0, 1)


def network_image(path: Path, width: int, height: int) -> torch.Tensor:
    """RGB resized (area) to width x height, uint8 (3, H, W)."""
    img = cv2.resize(read_image(path), (width, height), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))


def network_input(path: Path, width: int, height: int) -> torch.Tensor:
    """An image as the networks take it: RGB resized (area) to width x height, float32 in
    [0, 1], (3, H, W). Training and evaluation read images only through this."""
    return network_image(path, width, height).float() / 255.0
