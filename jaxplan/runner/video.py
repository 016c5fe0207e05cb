"""Episode videos: RGB frames to an MP4 file with OpenCV (``jaxplan render``)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

FPS = 8.0  # frames per second of an episode video: one environment step a frame


def write_mp4(path: Path, frames: Sequence[np.ndarray], fps: float = FPS) -> Path:
    """Write RGB uint8 frames (all one shape) as an MP4 (codec mp4v), replacing ``path``
    whole: written beside it, then renamed into place."""
    import cv2

    if not frames:
        raise ValueError("write_mp4 needs at least one frame")
    h, w = frames[0].shape[:2]
    path = Path(path)
    staging = path.with_name(path.stem + ".writing.mp4")
    writer = cv2.VideoWriter(str(staging), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write {staging}")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(frame, np.uint8), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    staging.replace(path)
    return path
