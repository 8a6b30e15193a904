"""The one interface every dataset reader yields: frames with their annotated instances.

All readers (REAL275, CAMERA25, Wild6D; synth data uses them too, being written in those layouts) produce
:class:`Frame` objects; ``ivfc render`` and ``ivfc export`` consume nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Instance:
    """One annotated object of a frame.

    index        : position in the frame's label lists (SPD ``_label.pkl`` order)
    instance_id  : its id in the frame's instance mask
    class_id     : NOCS class id 1..6; category its name (conventions.CATEGORIES)
    model        : model name as in the dataset (``_meta.txt`` / label ``model_list``)
    model_path   : path of the model file; ``model_kind`` says how to bring it into the NOCS frame
                   ('camera': NOCS-normalized, z-flipped in the file; 'real': metric, divide by ‖extents‖;
                   'nocs': already in the NOCS frame)
    R (3, 3), t (3,) metres, s (metric bbox diagonal): X_cam = s R p_nocs + t
    size (3,)    : NOCS-normalized extents (unit norm)
    bbox_xyxy    : tight 2D box of the visible mask in source pixels, x2/y2 exclusive
    handle_visible : mug handle visible (True for non-mugs)
    mug_shift (3,), mug_scale : the mug_meta transform already applied to pose and model, or None
    """

    index: int
    instance_id: int
    class_id: int
    category: str
    model: str
    model_path: Path
    model_kind: str
    R: np.ndarray
    t: np.ndarray
    s: float
    size: np.ndarray
    bbox_xyxy: tuple[int, int, int, int]
    handle_visible: bool = True
    mug_shift: np.ndarray | None = None
    mug_scale: float | None = None


@dataclass
class Frame:
    """One image of a dataset split with its annotated instances.

    frame      : path of the frame relative to the split, without suffix (e.g. 'scene_1/0000', '00012/0003',
                 'bowl/0001/1/0042'); ``sample_key`` builds shard keys from it
    color_path, depth_path, mask_path : files of the frame (coord_path for NOCS layouts, else None)
    K (3, 3)   : intrinsics of the source image; width, height in pixels
    depth_scale: metres per depth unit after ``conventions.decode_depth`` (0.001)
    """

    dataset: str
    split: str
    frame: str
    color_path: Path
    depth_path: Path
    mask_path: Path
    K: np.ndarray
    width: int
    height: int
    instances: list[Instance] = field(default_factory=list)
    coord_path: Path | None = None
    depth_scale: float = 0.001
