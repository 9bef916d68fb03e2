"""Datasets for VRD-Lightning.

Every dataset produces :class:`datamodules.scene.SceneArrays` per scenario, and its DataModule collates them into
the one batch contract, :class:`datamodules.batch.SceneBatch`. This package's ``__init__`` imports nothing heavy:
the serving process imports :mod:`datamodules.scene` without pulling in torch.
"""
