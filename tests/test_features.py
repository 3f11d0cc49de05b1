"""SIFT on crops of the detection mask against SIFT on the whole masked image."""

from __future__ import annotations

import numpy as np

from sfm_pseudo.config import SiftConfig
from sfm_pseudo.features import CROP_ALIGN, detect, mask_crops
from sfm_pseudo.images import read_image
from sfm_pseudo.manifest import load_manifest


def _two_sides_mask(h: int, w: int) -> np.ndarray:
    """The left and the right quarter (the right one shorter): two parts, two crops."""
    mask = np.zeros((h, w), bool)
    mask[:, : w // 4] = True
    mask[40:, w - w // 4 :] = True
    return mask


def test_mask_crops_cover_the_mask_on_the_octave_grid():
    mask = _two_sides_mask(384, 640)
    boxes = mask_crops(mask)
    assert len(boxes) == 2
    covered = np.zeros_like(mask)
    for rows, cols in boxes:
        assert rows.start % CROP_ALIGN == 0 and cols.start % CROP_ALIGN == 0
        covered[rows, cols] = True
    assert np.all(covered[mask])
    assert covered.mean() < 0.9
    # Most of the image masked: one crop, the whole image. Nothing masked: no crop.
    assert mask_crops(np.ones((384, 640), bool)) == [(slice(0, 384), slice(0, 640))]
    assert mask_crops(np.zeros((384, 640), bool)) == []


def test_crops_give_the_keypoints_of_the_whole_image_away_from_the_crop_border(pair_scene):
    m = load_manifest(pair_scene)
    gray = read_image(m.frames[0].images[m.ring[0]], grayscale=True)
    mask = _two_sides_mask(*gray.shape)
    assert len(mask_crops(mask)) == 2  # crops, not the whole-image fallback
    full = detect(gray, mask, SiftConfig(crops=False))
    crop = detect(gray, mask, SiftConfig(crops=True))
    assert abs(len(crop) - len(full)) <= 0.03 * len(full)
    iu, iv = np.round(crop.uv).astype(int).T
    assert np.all(mask[np.clip(iv, 0, 383), np.clip(iu, 0, 639)])  # only inside the mask
    key = {
        (round(float(u), 3), round(float(v), 3), round(float(o), 2)): i
        for i, ((u, v), o) in enumerate(zip(crop.uv, crop.orientation))
    }
    # Keypoints farther from every crop border than their descriptor's support.
    boxes = mask_crops(mask)
    interior = []
    for i, ((u, v), size) in enumerate(zip(full.uv, full.scale)):
        for rows, cols in boxes:
            if rows.start <= v < rows.stop and cols.start <= u < cols.stop:
                gap = min(u - cols.start, cols.stop - 1 - u, v - rows.start, rows.stop - 1 - v)
                if gap > 4 * size + 8:
                    interior.append(i)
                break
    found = [
        (
            i,
            key.get(
                (
                    round(float(full.uv[i, 0]), 3),
                    round(float(full.uv[i, 1]), 3),
                    round(float(full.orientation[i]), 2),
                )
            ),
        )
        for i in interior
    ]
    hits = [(i, j) for i, j in found if j is not None]
    assert len(hits) >= 0.99 * len(interior) and len(interior) > 0.5 * len(full)
    a, b = np.array(hits).T
    np.testing.assert_allclose(crop.descriptors[b], full.descriptors[a], atol=1e-6)
    np.testing.assert_allclose(crop.scale[b], full.scale[a], rtol=1e-6)


def test_root_sift_distances_are_hellinger_distances_of_the_plain_descriptors(pair_scene):
    """RootSIFT (sift.root): same keypoints; the squared distance of two descriptors is the
    twice the squared Hellinger distance of the L1-normalised plain ones, 2 - 2 sum sqrt(p q)."""
    m = load_manifest(pair_scene)
    gray = read_image(m.frames[0].images[m.ring[0]], grayscale=True)
    plain, root = (detect(gray, None, SiftConfig(root=r)) for r in (False, True))
    np.testing.assert_array_equal(plain.uv, root.uv)
    np.testing.assert_allclose(np.linalg.norm(root.descriptors, axis=1), 1, atol=1e-5)
    p = plain.descriptors[:50] / plain.descriptors[:50].sum(1, keepdims=True)
    q = plain.descriptors[50:100] / plain.descriptors[50:100].sum(1, keepdims=True)
    hellinger = 2 - 2 * np.sqrt(p[:, None] * q[None]).sum(-1)
    d2 = ((root.descriptors[:50, None] - root.descriptors[None, 50:100]) ** 2).sum(-1)
    np.testing.assert_allclose(d2, hellinger, atol=1e-4)


def test_sigma_is_opencv_s_first_level_blur(pair_scene):
    """sift.sigma reaches OpenCV: the keypoints are those of cv2.SIFT_create(sigma=...) on the
    same image, and a lower sigma keeps finer structure (more keypoints, of smaller size)."""
    import cv2

    m = load_manifest(pair_scene)
    gray = read_image(m.frames[0].images[m.ring[0]], grayscale=True)
    fine, lowe = (detect(gray, None, SiftConfig(sigma=s)) for s in (1.3, 1.6))
    cfg = SiftConfig()
    sift = cv2.SIFT_create(
        contrastThreshold=cfg.contrast_threshold,
        edgeThreshold=cfg.edge_threshold,
        sigma=1.3,
        enable_precise_upscale=cfg.precise_upscale,
    )
    reference = cv2.KeyPoint_convert(sift.detect(gray, None))
    order = lambda uv: uv[np.lexsort(uv.T)]  # noqa: E731
    np.testing.assert_allclose(order(fine.uv), order(reference), atol=1e-4)
    assert len(fine) > 1.1 * len(lowe)
    assert np.median(fine.scale) < np.median(lowe.scale)
