"""Scoring a checkpoint on a split (`evaluate`): the camera input beside its controls (`inputs`), a
LiDAR-only model and no-model baselines on fixed masks (`passes`), summed by `scores` into a
`report`. Import the submodules; this file imports none of them.
"""
