"""The scene calibration: what the scene's matches say of its rig's rotations.

- `file`: calibration.json and a rig's calibration, their formats and readers (every consumer
  imports this);
- `rig`: the scenes of one rig pooled into one fit (`calibrate --rig`);
- `fit`: the fit of each camera's re-orientation;
- `verify`: the no-harm decision on held-out tracks (`held_out`: what the fit did not see);
- `report`: what calibration.json says;
- `evidence`: what a scene can tell (positions, baselines, depths under a correction);
- `models`: the other explanations of the residuals (one turn of the rig, the time model);
- `timing`: the time model (trigger offsets and a rolling shutter), its fit and application;
- `track_problem`: the reprojection adjustment of multi-view tracks that both models use;
- `diagnosis`: the residuals of a calibrated scene, for evaluate-pseudo.

The stage itself is `sfm_pseudo/calibrate.py` (`calibrate`, `solve`).
"""
