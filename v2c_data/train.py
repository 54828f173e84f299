"""Moved: TSM training is :mod:`v2c_data.action.train`, checkpoints load with :func:`v2c_data.action.model.load_model`.

Kept for one release: ``from v2c_data.train import train_action, load_model`` still works, with a
DeprecationWarning naming the new place.
"""

from v2c_data._moved import moved

__getattr__ = moved(__name__, "v2c_data.action.train", "v2c_data.action.model", "v2c_data.action.data")
