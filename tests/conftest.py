"""Shared pytest setup."""

import os

# OpenCV reads EXR only when asked to, and must be told before cv2 is imported.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
