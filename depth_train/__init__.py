"""depth_train: surround-view depth networks pretrained on sfm-pseudo caches.

config (ModelConfig, TrainConfig), data (the surround dataset), networks, losses, train (the
two stages) and evaluate; see DESIGN.md.
"""
