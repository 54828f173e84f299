"""The object-centric pre-annotation pipeline: keyframes, detection, tracking, selection, naming, action."""
