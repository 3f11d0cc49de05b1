"""Forward motion near the focus of expansion (issue 50): where the front camera looks along
the car's motion, motion stereo has no parallax, so a match there pins no depth. The pipeline
must drop such points (the motion bound on sigma / depth) or get them right; rendered depth is
the truth."""

from __future__ import annotations

import h5py
import numpy as np

from sfm_pseudo.cache import pseudo_depth_path
from sfm_pseudo.manifest import load_manifest


def _angle_to_motion(frame, nxt, cam, uv: np.ndarray) -> np.ndarray:
    """(N,) degrees between each pixel's ray and the camera's direction of travel (the focus of
    expansion is where it is 0)."""
    W, V = frame.world_from_camera(cam), nxt.world_from_camera(cam)
    t = V[:3, 3] - W[:3, 3]
    t /= np.linalg.norm(t)
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(cam.K).T @ W[:3, :3].T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.abs(rays @ t), 0.0, 1.0)))


def test_no_gross_error_near_the_focus_of_expansion(surround_scene, surround_pseudo):
    m = load_manifest(surround_scene, check_images=False)
    cam = m.cameras["CAM_FRONT"]
    near, gross, seen = 0, 0, 0
    with h5py.File(pseudo_depth_path(surround_pseudo, m.scene), "r") as f:
        for k, frame in enumerate(m.frames):
            nxt = m.frames[k + 1] if k + 1 < len(m.frames) else m.frames[k - 1]
            uv, z = f[f"{frame.id}/CAM_FRONT/uv"][()], f[f"{frame.id}/CAM_FRONT/depth"][()]
            gt = np.load(frame.depth["CAM_FRONT"])
            gt = gt[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
            angle = _angle_to_motion(frame, nxt, cam, uv)
            close = angle < 20.0  # the middle of the front camera (its hfov is 75 deg)
            seen += len(z)
            near += int(close.sum())
            gross += int((np.abs(z[close] - gt[close]) / gt[close] > 0.1).sum())
    assert seen > 500  # the front camera has points (its rig pairs and the sides)
    assert gross <= max(1, 0.01 * near)  # low parallax: dropped, or right
