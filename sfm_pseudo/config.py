"""The options of every pipeline stage, and its named presets.

Frozen dataclasses a user sets from files (`--config FILE`, `--set FIELD=VALUE`) or from Python;
each checks its own fields. Pixel thresholds are in pixels of the original image (the size the
manifest declares), whatever the working resolution. The stage modules take these
(`extract_matches(..., cfg=ExtractConfig())`); this module imports nothing heavy, so that the
command line can show them before numpy's solvers, OpenCV or h5py load.

    from sfm_pseudo.config import EXTRACT_PRESETS, TRIANGULATE_PRESETS
    cfg = dataclasses.replace(EXTRACT_PRESETS["overlap"], temporal=False)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

# Bump when a stage's results change for the same inputs and config: part of its cache key, so
# that a cache written by the older code is recomputed, not reused.
EXTRACT_ALGORITHM = 1
TRIANGULATE_ALGORITHM = 4
CALIBRATE_ALGORITHM = 11  # 11: the time model fitted on tracks and applied, the rig/motion guard

TRIANGULATION_METHODS = ("midpoint", "dlt")  # geometry.TRIANGULATORS holds their functions
# the largest bound a fit may have (a file could hold any: load_calibration checks it)
MAX_ROTATION_DEG = 30.0


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True)
class SiftConfig:
    """SIFT keypoints and descriptors.

    Args:
        backend: "opencv" (cv2.SIFT) or "colmap" (pycolmap's SIFT).
        contrast_threshold: OpenCV's contrastThreshold, >= 0 (COLMAP: peak_threshold = this / 3);
            lower keeps fainter keypoints.
        edge_threshold: OpenCV's edgeThreshold, > 0: keypoints on edges with a principal
            curvature ratio above this are dropped.
        max_features: cap on keypoints per image, 0 = none (a cap starves the overlap regions).
        precise_upscale: OpenCV's enable_precise_upscale (exact 2x upsampling of octave -1).
        sigma: the opencv backend's blur of its first scale level (OpenCV's sigma), > 0;
            lower keeps finer structure in the first octave, and more of it matches. 1.4, not
            Lowe's 1.6 (the paper preset's): 13-22% more points at 0.97-1.00x the error on
            rendered rigs, 2-3% more on DDAD and PandaSet at no higher error
            (benchmarks/results/sift_sigma.md). COLMAP's SIFT has its own (VLFeat's) and
            ignores it.
        scale: working resolution as a fraction of the original image, in (0, 1]; keypoints are
            stored in original pixels either way.
        crops: detect on crops of the region mask's parts instead of the whole image
            (features.mask_crops).
        root: RootSIFT descriptors for the opencv backend (the square root of the
            L1-normalised descriptor, whose Euclidean distances are Hellinger distances of the
            original; Arandjelovic and Zisserman 2012); COLMAP's SIFT always gives them. False
            gives OpenCV's plain descriptors (the paper preset).
    """

    backend: str = "opencv"
    contrast_threshold: float = 0.01
    edge_threshold: float = 8.0
    max_features: int = 0
    precise_upscale: bool = True
    sigma: float = 1.4
    scale: float = 1.0
    crops: bool = True
    root: bool = True

    def __post_init__(self):
        if self.backend not in ("opencv", "colmap"):
            raise ValueError(f"unknown SIFT backend '{self.backend}' (opencv or colmap)")
        if not 0 < self.scale <= 1:
            raise ValueError("scale must be in (0, 1]")
        if isinstance(self.max_features, bool) or self.max_features < 0:
            raise ValueError(f"max_features must be >= 0 (0 = no cap), got {self.max_features}")
        if not (_finite(self.contrast_threshold) and self.contrast_threshold >= 0):
            raise ValueError(
                f"contrast_threshold must be a finite number >= 0, got {self.contrast_threshold}"
            )
        if not (_finite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma must be a finite number > 0, got {self.sigma}")
        if not (_finite(self.edge_threshold) and self.edge_threshold > 0):
            raise ValueError(
                f"edge_threshold must be a finite number > 0, got {self.edge_threshold}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class MatchConfig:
    """Descriptor matching and the epipolar filter.

    Args:
        ratio: Lowe's ratio test, in (0, 1]: nearest / second-nearest descriptor distance.
        mutual: keep a match only if each keypoint is the other's nearest neighbour.
        matcher: "auto", "brute" (exact) or "flann" (OpenCV's kd-trees, approximate).
        flann_above: with "auto", FLANN when n_a x n_b candidate pairs exceed this (20k x 20k).
        gamma: epipolar threshold, px, > 0: a match farther than this from its epipolar line in
            either image is dropped (the paper's gamma).
        guided_band: px, >= gamma or 0: compare only keypoints this close to each other's
            epipolar line (0 = every keypoint of the region).
        guided_near: m, >= 0: with guided_band, keep only the matches where a keypoint's ray
            between this depth and infinity appears, searched there first and then along the
            whole band for the survivors (the same matches as the whole band, filtered), as
            the poses are metric; 0 = the whole line. It pays only where the segments are short
            beside the lines (benchmarks/results/extract.md; 2 m on the DDAD sample: 0.7x the
            comparisons, about the same time).
    """

    ratio: float = 0.75
    mutual: bool = True
    matcher: str = "auto"
    flann_above: int = 400_000_000
    gamma: float = 1.0
    guided_band: float = 16.0
    guided_near: float = 0.0

    def __post_init__(self):
        if not (_finite(self.guided_near) and self.guided_near >= 0):
            raise ValueError(f"guided_near must be a finite number >= 0, got {self.guided_near}")
        if self.matcher not in ("auto", "brute", "flann"):
            raise ValueError(f"unknown matcher '{self.matcher}' (auto, brute or flann)")
        if not 0 < self.ratio <= 1:
            raise ValueError("ratio must be in (0, 1]")
        if self.flann_above < 0:
            raise ValueError(f"flann_above must be >= 0, got {self.flann_above}")
        if not (_finite(self.gamma) and self.gamma > 0):
            raise ValueError("gamma must be a finite number > 0")
        if not (_finite(self.guided_band) and self.guided_band >= 0):
            raise ValueError("guided_band must be >= 0 (0 = unguided)")
        if 0 < self.guided_band < self.gamma:
            raise ValueError(
                f"guided_band ({self.guided_band}) must not be below gamma ({self.gamma}): "
                "matches between the two would be lost"
            )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RegionConfig:
    """Where two neighbouring cameras are searched for matches.

    Args:
        rule: "overlap" (where the calibrated frusta overlap), "paper" (the left and right
            image fractions, SurroundDepth's) or "full" (the whole images).
        fraction: paper rule: the width fraction of each image, in (0, 1].
        near: overlap rule: the near end of the frustum depth range, m, > 0.
        far: overlap rule: the far end, m, > near.
        margin: overlap rule: dilation of the region, as a fraction of the image width.
    """

    rule: str = "overlap"
    fraction: float = 0.33
    near: float = 2.0
    far: float = 80.0
    margin: float = 0.03

    def __post_init__(self):
        if self.rule not in ("overlap", "paper", "full"):
            raise ValueError(f"unknown region rule '{self.rule}' (overlap, paper or full)")
        if not 0 < self.fraction <= 1:
            raise ValueError("region fraction must be in (0, 1]")
        if not 0 < self.near < self.far:
            raise ValueError("need 0 < near < far")

    def to_dict(self) -> dict:
        return asdict(self)


def _check_device(device) -> None:
    """A torch device this machine has: cpu, cuda or cuda:N (torch is imported only for cuda)."""
    kind, _, index = str(device).partition(":")
    if (
        not isinstance(device, str)
        or kind not in ("cpu", "cuda")
        or (index and not (kind == "cuda" and index.isdigit()))
    ):
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {device!r}")
    if kind == "cuda":
        import torch

        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if int(index or 0) >= count:
            raise ValueError(
                f"device {device}: torch {torch.__version__} sees {count} CUDA device(s) here"
            )


@dataclass(frozen=True)
class ExtractConfig:
    """Stage extract-matches.

    Args:
        sift: the keypoints (SiftConfig).
        region: where pairs are searched (RegionConfig).
        match: matching and the epipolar filter (MatchConfig).
        use_world_poses: each camera's per-frame world pose for F when the manifest has them,
            else the rig calibration.
        temporal: also match each camera with itself in the next frame (needs world poses):
            the scene calibration's depth check and the multi-view tracks.
        temporal_window: with temporal, each camera is matched with itself in each of the
            next this many frames, >= 1 (COLMAP's sequential matching with this overlap): a
            point that one frame misses still joins its track, and the longer baseline gives
            its motion stereo depth a smaller sigma (benchmarks/bench_colmap_rig.py).
        motion: with temporal, SIFT over each whole image (not only its overlaps) and every
            keypoint matched over time: the motion stereo points (TriangulateConfig.motion_points).
        cross_time: with motion, each ring pair also matched across time (camera i at t with
            its neighbour at t+1, and the other way round): the points two cameras see at
            different times only, and longer tracks.
        device: where guided matching runs: "cpu", "cuda" or "cuda:N" (torch's devices). The
            matches are the same on every device (up to float rounding at the band's edge), so
            the device is not part of the cache key.
    """

    sift: SiftConfig = field(default_factory=SiftConfig)
    region: RegionConfig = field(default_factory=RegionConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    use_world_poses: bool = True
    temporal: bool = True
    temporal_window: int = 2
    motion: bool = True
    cross_time: bool = True
    device: str = "cpu"

    def __post_init__(self):
        _check_device(self.device)
        if isinstance(self.temporal_window, bool) or not (
            isinstance(self.temporal_window, int) and self.temporal_window >= 1
        ):
            raise ValueError(f"temporal_window must be an integer >= 1, got {self.temporal_window}")

    def to_dict(self) -> dict:
        """The cache key: every field (asdict, so a new one cannot be left out) and the
        algorithm's version."""
        key = {**asdict(self), "algorithm": EXTRACT_ALGORITHM}
        del key["device"]  # where it ran, not what it computed
        return key


@dataclass(frozen=True)
class TriangulateConfig:
    """Stage triangulate.

    Args:
        method: the two-view triangulator when tracks is False: "midpoint" or "dlt".
        tracks: triangulate multi-view tracks over pairs and frames (else each pair alone).
        calibrate: correct the rig's rotations from the scene first (stage calibrate).
        gamma: epipolar gate, px, both images; None = adaptive per pair (gate_sigmas).
        max_reproj: reprojection gate, px, every view; None = adaptive.
        gate_sigmas: adaptive gates: this many robust sigmas of a pair's residuals...
        gate_floor: ...but at least this many px.
        min_depth: nearest depth kept, m.
        max_depth: farthest depth kept, m.
        min_angle: smallest triangulation angle kept, degrees.
        pixel_sigma: matching noise assumed for each point's depth sigma, px, in (0, 100].
        max_rel_sigma: drop the depths whose sigma / depth is above this (each image of a
            track on its own); None = keep them.
        motion_points: keep the tracks whose depth rests on the world poses alone: seen by
            one camera over frames (motion stereo) or by two cameras only at different times
            (ExtractConfig.cross_time); an object that moves gets a wrong depth...
        motion_max_rel_sigma: ...in each image where their sigma / depth is at most this, in
            (0, 1]: their angles are often smaller than the rig's
            (benchmarks/bench_colmap_rig.py sweeps it).
        rig_calibration: a rig's NAME.calibration.json (`calibrate --rig NAME`): its rotations
            where the scene's own calibration is not confirmed by a check that sees depth
            (one frame, a car standing still); empty: the scene's own only.
    """

    method: str = "midpoint"
    tracks: bool = True
    calibrate: bool = True
    gamma: float | None = None
    max_reproj: float | None = None
    gate_sigmas: float = 3.0
    gate_floor: float = 1.0
    min_depth: float = 0.5
    max_depth: float = 200.0
    min_angle: float = 0.25
    pixel_sigma: float = 0.5
    max_rel_sigma: float | None = None
    motion_points: bool = True
    motion_max_rel_sigma: float = 0.02
    rig_calibration: str = ""

    def __post_init__(self):
        if not isinstance(self.rig_calibration, str):
            raise ValueError(f"rig_calibration must be a path, got {self.rig_calibration!r}")
        if self.method not in TRIANGULATION_METHODS:
            raise ValueError(f"unknown triangulation method '{self.method}' (midpoint or dlt)")
        for name in ("gamma", "max_reproj", "max_rel_sigma"):
            value = getattr(self, name)
            if value is not None and not (_finite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        for name in ("gate_sigmas", "gate_floor", "pixel_sigma"):
            if not (_finite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        # matching noise of 100 px is no match; beyond, sigmas overflow to inf
        if self.pixel_sigma > 100:
            raise ValueError(f"pixel_sigma must be at most 100 px, got {self.pixel_sigma}")
        if not (_finite(self.motion_max_rel_sigma) and 0 < self.motion_max_rel_sigma <= 1):
            raise ValueError(
                f"motion_max_rel_sigma must be in (0, 1], got {self.motion_max_rel_sigma}"
            )
        if not (_finite(self.min_angle) and self.min_angle >= 0):
            raise ValueError(f"min_angle must be a finite number >= 0, got {self.min_angle}")
        if not (_finite(self.max_depth) and 0 <= self.min_depth < self.max_depth):
            raise ValueError("need 0 <= min_depth < max_depth, both finite")

    def to_dict(self) -> dict:
        return {**asdict(self), "algorithm": TRIANGULATE_ALGORITHM}


@dataclass(frozen=True)
class CalibrateConfig:
    """Stage calibrate: the rig's rotations as the scene measures them (docs/pipeline.md).

    Args:
        max_rotation_deg: bound on each camera's correction, degrees, in (0, 30].
        prior_deg: 1-sigma prior on each correction, degrees (weak: it fixes only what the
            scene does not observe).
        loss_scales: Cauchy scale of each round of the fit, px, coarse to fine.
        holdout: fraction of the tracks kept out of the fit to verify it, in (0, 1).
        max_edges: matches in the fit (a random subset beyond that).
        min_edges: fewer matches: no correction.
        max_tracks: multi-view tracks in the reprojection refinement (a random subset beyond
            that; a subset of 1000 left 17-24% more relative rotation error on the rendered
            4-frame rings, benchmarks/results/calibration.md).
        observable_deg: correct the directions the scene measures to this 1-sigma, degrees...
        significance: ...and, with one frame, the others whose fitted change exceeds this
            many sigma.
        min_pair_matches: a pair with fewer matches is warned of as barely overlapping.
        neutral_ratio: depth-neutral: a direction that moves depth by at most this fraction of
            what 1 px along the epipolar line does.
        neutral_tolerance: ...and that, applied, moves the held-out depths of every ring pair
            by at most this many noise sigmas (the median of each pair's).
        chi2_quantile: the correction must be significant at this level against the matching
            noise and preferred at this level by what was held out (a sign test over the
            held-out tracks, or matches), and so must a move along a direction the scene
            barely measures, in (0, 1).
        worse_factor: a pair whose residual spread grows by this factor under the correction
            is flagged and its points dropped, >= 1.
        reference_camera: hold this camera at its given calibration, as COLMAP's rig
            adjustment holds its reference sensor: the others are corrected relative to it, and
            the rig's common rotation (its roll about a straight drive's direction of travel is
            barely measured, and no depth depends on it) is the reference's. Empty: no camera
            is assumed right.
        seed: the random subset of the fit and the held-out split.
    """

    max_rotation_deg: float = 3.0
    prior_deg: float = 1.0
    loss_scales: tuple[float, ...] = (3.0, 1.0)
    holdout: float = 0.2
    max_edges: int = 20000
    min_edges: int = 50
    max_tracks: int = 20000
    observable_deg: float = 0.05
    significance: float = 3.0
    min_pair_matches: int = 15
    neutral_ratio: float = 0.1
    neutral_tolerance: float = 0.5
    chi2_quantile: float = 0.999
    worse_factor: float = 1.25
    reference_camera: str = ""
    seed: int = 0

    def __post_init__(self):
        checks = {
            "max_rotation_deg": 0 < self.max_rotation_deg <= MAX_ROTATION_DEG,
            "prior_deg": self.prior_deg > 0,
            "observable_deg": self.observable_deg > 0,
            "significance": self.significance >= 0,
            "holdout": 0 < self.holdout < 1,
            "max_edges": self.max_edges >= self.min_edges > 0,
            "neutral_ratio": 0 <= self.neutral_ratio <= 1,
            "neutral_tolerance": self.neutral_tolerance >= 0,
            "chi2_quantile": 0 < self.chi2_quantile < 1,
            "worse_factor": self.worse_factor >= 1,
            "loss_scales": len(self.loss_scales) > 0
            and all(_finite(s) and s > 0 for s in self.loss_scales),
            "max_tracks": self.max_tracks > 0,
            "min_pair_matches": self.min_pair_matches > 0,
            "seed": 0 <= self.seed < 2**32,  # numpy's seeds
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (isinstance(value, float) and not math.isfinite(value)):
                raise ValueError(f"calibrate: invalid {name} = {value}")

    def check_manifest(self, m, where: str = "") -> None:
        """ValueError naming the field when a value cannot hold for the scene `m` (a Manifest):
        checked at the door, before any scene runs."""
        if self.reference_camera and self.reference_camera not in m.ring:
            raise ValueError(
                f"{where}reference_camera: '{self.reference_camera}' is not a camera of the "
                f"ring of {m.file.name} ({', '.join(m.ring)})"
            )

    def to_dict(self) -> dict:
        return {
            **asdict(self),
            "loss_scales": list(self.loss_scales),
            "algorithm": CALIBRATE_ALGORITHM,
        }


@dataclass(frozen=True)
class EvalConfig:
    """Stage evaluate-pseudo: pseudo depths against ground truth.

    Args:
        window_radius: LiDAR ground truth: the median of the valid depths within this many px
            of each point (0: the pixel itself; dense ground truth always uses the pixel).
        max_depth: ground truth beyond this many m is not scored.
        pictures: also write the PNGs (error maps, calibration residuals).
        edge_radius: LiDAR ground truth: an outlier with a valid depth within this many px
            that agrees with it (within 10%) is classed `ground truth at an edge`
            (outliers.by_cause; the LiDAR sees past occluding edges the camera does not).
    """

    window_radius: int = 2
    max_depth: float = 200.0
    pictures: bool = True
    edge_radius: int = 7

    def __post_init__(self):
        if isinstance(self.window_radius, bool) or not 0 <= self.window_radius <= 64:
            raise ValueError(f"window_radius must be an integer in 0..64, got {self.window_radius}")
        if not (_finite(self.max_depth) and self.max_depth > 0):
            raise ValueError(f"max_depth must be a finite number > 0, got {self.max_depth}")
        if isinstance(self.edge_radius, bool) or not 0 <= self.edge_radius <= 64:
            raise ValueError(f"edge_radius must be an integer in 0..64, got {self.edge_radius}")

    def to_dict(self) -> dict:
        return asdict(self)


EXTRACT_PRESETS = {
    # SurroundDepth's recipe: plain SIFT (contrast 0.01, edge 8, sigma 1.6, OpenCV's descriptors)
    # at full resolution, fixed thirds, one-way ratio test 0.75 over the whole region, gamma 1 px
    # in both images.
    "paper": ExtractConfig(
        sift=SiftConfig(precise_upscale=False, crops=False, root=False, sigma=1.6),
        region=RegionConfig(rule="paper", fraction=0.33),
        match=MatchConfig(mutual=False, guided_band=0.0),
        temporal=False,
    ),
    # Calibrated overlap regions, guided mutual matching, SIFT on crops, temporal matches for the
    # scene calibration and the multi-view tracks, and over whole images for motion stereo.
    "overlap": ExtractConfig(),
}

TRIANGULATE_PRESETS = {
    # SurroundDepth: the given calibration, gamma 1 px, each pair on its own, 0 < z < 200 m.
    "paper": TriangulateConfig(
        tracks=False,
        calibrate=False,
        gamma=1.0,
        min_depth=1e-6,
        max_depth=200.0,
        max_reproj=1e9,
        min_angle=0.0,
    ),
    "default": TriangulateConfig(),
}
