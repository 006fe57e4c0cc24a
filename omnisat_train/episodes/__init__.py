"""Episode sources: one reader per on-disk format, explicit conversions, and the named dev datasets."""

from omnisat_train.episodes.convert import (
    axis_angle_to_rotmat,
    poses_to_deltas,
    quat_to_axis_angle,
    quat_to_axis_angle_dims,
    quat_to_rotmat,
    resample,
    rotmat_to_axis_angle,
    rotmat_to_quat,
    select_dims,
    split_at_gaps,
)
from omnisat_train.episodes.episode import Episode, chunk_episodes
from omnisat_train.episodes.hdf5 import read_robomimic_hdf5
from omnisat_train.episodes.lerobot import read_lerobot
from omnisat_train.episodes.npz import read_npz
from omnisat_train.episodes.registry import DEV_DATASETS, DevDataset, load_dev_dataset
from omnisat_train.episodes.rlds import read_rlds_tfrecord

__all__ = [
    "DEV_DATASETS",
    "DevDataset",
    "Episode",
    "axis_angle_to_rotmat",
    "chunk_episodes",
    "load_dev_dataset",
    "poses_to_deltas",
    "quat_to_axis_angle",
    "quat_to_axis_angle_dims",
    "quat_to_rotmat",
    "read_lerobot",
    "read_npz",
    "read_rlds_tfrecord",
    "read_robomimic_hdf5",
    "resample",
    "rotmat_to_axis_angle",
    "rotmat_to_quat",
    "select_dims",
    "split_at_gaps",
]
