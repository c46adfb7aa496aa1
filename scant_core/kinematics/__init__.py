"""Kinematics for rigged specimens (no bpy): joint angles and keypoint tracks in, a pose per frame out.

``skeleton``: forward kinematics with Blender's bone conventions; ``io``:
joint-angle files and DeepLabCut / anipose / SLEAP keypoint files, resampling to the scene's
frame rate; ``ik``: bones fitted to keypoints; ``retarget``: motion moved
between specimens; ``gait``: procedural tripod and wave walks.
"""

from .gait import Gait, walk
from .ik import Fit, default_limits, fit_keypoints, joint_names, joint_tracks, skeleton_points
from .io import (KinematicsError, Tracks, read_joint_angles, read_keypoints, read_mapping, read_sleap_h5,
                 resample_angles, resample_tracks, write_joint_angles, write_keypoints_dlc)
from .job import build_motion, check_sources, read_rig
from .retarget import lengths_from_tracks, retarget_motion
from .skeleton import Motion, Skeleton, euler_xyz, rest_matrix

__all__ = ["build_motion", "check_sources", "Fit", "Gait", "KinematicsError", "Motion", "Skeleton", "Tracks",
           "default_limits", "euler_xyz", "fit_keypoints", "joint_names", "joint_tracks", "lengths_from_tracks",
           "read_joint_angles", "read_keypoints", "read_mapping", "read_rig", "read_sleap_h5", "resample_angles",
           "resample_tracks", "rest_matrix", "retarget_motion", "skeleton_points", "walk", "write_joint_angles",
           "write_keypoints_dlc"]
