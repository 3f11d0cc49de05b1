"""depth_train: surround-view depth networks pretrained on sfm-pseudo caches.

The networks, datasets, losses and training stages arrive with their issues; the package
exists now so that the layout of DESIGN.md holds from the first commit.
"""
