"""Review: the decision journal (:mod:`v2c_data.review.store`) and the Gradio app (``app.py``).

Importing this package loads only the store (no Gradio).
"""

from v2c_data.review.store import (
    DECISIONS,
    GROUND_TRUTH_STATUSES,
    RECORD_STATUSES,
    STATUSES,
    Decision,
    NewNameError,
    ReviewError,
    ReviewStore,
    normalize_fields,
)

__all__ = [
    "DECISIONS",
    "GROUND_TRUTH_STATUSES",
    "RECORD_STATUSES",
    "STATUSES",
    "Decision",
    "NewNameError",
    "ReviewError",
    "ReviewStore",
    "normalize_fields",
]
