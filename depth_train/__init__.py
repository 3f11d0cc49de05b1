"""depth_train: surround-view depth networks pretrained on sfm-pseudo caches.

config (ModelConfig, TrainConfig), data (the surround dataset), networks, losses, train (the
two stages) and evaluate; see docs/formats.md for its files.
"""
