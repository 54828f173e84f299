"""Moved: the TSM is :mod:`v2c_data.action.model`, its frame sampling and views :mod:`v2c_data.action.data`.

Kept for one release: ``from v2c_data.pipeline.action import TSM`` still works, with a DeprecationWarning
naming the new place.
"""

from v2c_data._moved import moved

__getattr__ = moved(__name__, "v2c_data.action.model", "v2c_data.action.data")
