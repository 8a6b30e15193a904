"""Data shipped with ivfc.

``spd_mean_points_emb.npy``: SPD's released per-category priors (object-deformnet, MIT licence, see
``spd_LICENSE.txt``): float64 (6, 1024, 3), order bottle, bowl, camera, can, laptop, mug, NOCS units; the mug
prior is in SPD's re-centred mug frame. ``ivfc demo`` and the tests build consensus meshes from it.
"""
from pathlib import Path

SPD_MEAN_POINTS = Path(__file__).with_name("spd_mean_points_emb.npy")
