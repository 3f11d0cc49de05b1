"""The scene calibration: what the scene's matches say of its rig's rotations.

- `file`: calibration.json, its format and its reader (every consumer imports this);
- `fit`: the fit of each camera's re-orientation;
- `verify`: the no-harm decision on held-out tracks;
- `report`: what calibration.json says;
- `evidence`: what a scene can tell (positions, baselines, depths under a correction);
- `models`: the other explanations of the residuals (trigger offsets, ...);
- `diagnosis`: the residuals of a calibrated scene, for evaluate-pseudo.

The stage itself is `sfm_pseudo/calibrate.py` (`calibrate`, `solve`).
"""
