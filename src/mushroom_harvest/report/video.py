"""Writing rendered frames to a video file (.mp4 through imageio-ffmpeg, or .gif)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from ..config import ConfigError


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Write RGB frames (HxWx3 uint8); the suffix picks the format."""
    path = Path(path)
    if not frames:
        raise ConfigError(f"{path}: no frames to write")
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ConfigError(f"{path}: video must end in .mp4 or .gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
    else:
        # macro_block_size=8 with even sizes keeps ffmpeg from resizing; yuv420p plays everywhere.
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8,
                                pixelformat="yuv420p") as writer:
            for f in frames:
                writer.append_data(f)
    return path
