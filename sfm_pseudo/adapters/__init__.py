"""Dataset adapters: turn datasets on disk into sfm-pseudo manifests (one per scene)."""
