"""Moved: action testing is :mod:`v2c_data.action.test`, the clips dataset :mod:`v2c_data.action.data`.

Kept for one release: ``from v2c_data.pipeline.action_test import run_action_test`` still works, with a
DeprecationWarning naming the new place.
"""

from v2c_data._moved import moved

__getattr__ = moved(__name__, "v2c_data.action.test", "v2c_data.action.data", "v2c_data.action.model",
                    "v2c_data.action.topk")  # fmt: skip
