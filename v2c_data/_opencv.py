"""OpenCV, imported with v2c's log settings: ``from v2c_data._opencv import cv2``.

Bad files are recorded with their reason; FFmpeg's own chatter about them ("moov atom not found") only
clutters the progress bar. Set these variables yourself to see it.
"""

import os

os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

import cv2  # noqa: E402 - after the log settings above

__all__ = ["cv2"]
