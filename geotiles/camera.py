"""Pinhole camera over flat ground: where each pixel of a UAV view lands on the ground.

Frames. The ground frame is local and metric: x = east, y = north, z = up, origin on the ground
at the location centre. Image coordinates are continuous pixels with the origin at the top-left
corner of the top-left pixel (so pixel (i, j) covers [i, i+1] x [j, j+1] and its centre is at
(i + 0.5, j + 0.5)); u grows to the right, v downwards.

A nadir camera with heading h (compass bearing, degrees clockwise from north) has the top of
its image pointing towards bearing h. Off-nadir tilt leans the optical axis by ``tilt_deg`` from
the vertical towards the compass bearing ``tilt_azimuth_deg``. Because the ground is a plane,
the whole image-to-ground mapping is one 3x3 homography, which is what the renderer needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# A 24 mm-equivalent lens (DJI Mini / Air / Mavic 3 class, sold as 82-84 deg diagonal field of
# view) on a 4:3 frame: 2 * atan(0.8 * tan(84 / 2)) = 71.5 deg horizontally.
DEFAULT_HFOV_DEG = 72.0
# Rays closer than this to the horizon would put the footprint's far edge absurdly far away
# (and at the horizon, at infinity), so such poses are refused rather than rendered.
MIN_DEPRESSION_DEG = 10.0


@dataclass(frozen=True)
class Camera:
    """Image size in pixels and horizontal field of view; square pixels, centred principal point."""

    width_px: int
    height_px: int
    hfov_deg: float

    def __post_init__(self):
        if self.width_px < 1 or self.height_px < 1:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if not 0.0 < self.hfov_deg < 180.0:
            raise ValueError(f"horizontal field of view must be in (0, 180) deg, got {self.hfov_deg}")

    @property
    def focal_px(self) -> float:
        return (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def intrinsics(self) -> np.ndarray:
        f = self.focal_px
        return np.array(
            [[f, 0.0, self.width_px / 2.0], [0.0, f, self.height_px / 2.0], [0.0, 0.0, 1.0]]
        )

    def corners_px(self) -> np.ndarray:
        """Image corners: top-left, top-right, bottom-right, bottom-left."""
        w, h = self.width_px, self.height_px
        return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])


def check_horizon(camera: Camera, max_tilt_deg: float) -> None:
    """Refuse settings under which a view tilted by up to ``max_tilt_deg`` would have a corner
    ray within MIN_DEPRESSION_DEG of the horizon (:func:`image_to_ground` refuses such a pose),
    before any view is drawn."""
    half_diagonal = math.degrees(
        math.atan(math.hypot(camera.width_px, camera.height_px) / 2 / camera.focal_px))
    if half_diagonal + max_tilt_deg > 90.0 - MIN_DEPRESSION_DEG:
        from .errors import InputError

        raise InputError(None, f"hfov_deg {camera.hfov_deg:g} tilted by max_tilt_deg "
                               f"{max_tilt_deg:g} would see the horizon")


@dataclass(frozen=True)
class Pose:
    """Camera position (metres, relative to the location centre) and orientation (degrees)."""

    altitude_m: float
    heading_deg: float = 0.0
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    east_m: float = 0.0
    north_m: float = 0.0

    def __post_init__(self):
        if not self.altitude_m > 0.0:
            raise ValueError(f"altitude above ground must be positive, got {self.altitude_m}")


def _rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' formula: rotation by ``angle_rad`` about the unit vector ``axis``."""
    x, y, z = axis
    cross = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle_rad) * cross + (1.0 - math.cos(angle_rad)) * cross @ cross


def world_from_camera(pose: Pose) -> np.ndarray:
    """Rotation whose columns are the camera's x (image right), y (image down) and optical axis
    expressed in the ground frame."""
    h = math.radians(pose.heading_deg)
    forward = np.array([math.sin(h), math.cos(h), 0.0])  # towards the top of the image
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    nadir = np.column_stack([right, -forward, [0.0, 0.0, -1.0]])
    a = math.radians(pose.tilt_azimuth_deg)
    # Turning the downward axis about this horizontal axis moves it towards bearing a.
    tilt_axis = np.array([math.cos(a), -math.sin(a), 0.0])
    return _rotation_about(tilt_axis, math.radians(pose.tilt_deg)) @ nadir


def camera_centre(pose: Pose) -> np.ndarray:
    return np.array([pose.east_m, pose.north_m, pose.altitude_m])


def ground_to_image(camera: Camera, pose: Pose) -> np.ndarray:
    """Homography taking ground (east, north, 1) on z = 0 to image (u, v, 1), up to scale."""
    camera_from_world = world_from_camera(pose).T
    translation = -camera_from_world @ camera_centre(pose)
    # On the plane z = 0 the third world axis drops out of the projection.
    extrinsic = np.column_stack([camera_from_world[:, 0], camera_from_world[:, 1], translation])
    return camera.intrinsics() @ extrinsic


def image_to_ground(camera: Camera, pose: Pose) -> np.ndarray:
    """Homography taking image (u, v, 1) to ground (east, north, 1); refuses horizon-grazing poses."""
    rays = world_from_camera(pose) @ np.linalg.solve(
        camera.intrinsics(), np.column_stack([camera.corners_px(), np.ones(4)]).T
    )
    depression = np.degrees(np.arctan2(-rays[2], np.hypot(rays[0], rays[1])))
    if depression.min() < MIN_DEPRESSION_DEG:
        raise ValueError(
            f"a corner ray is {depression.min():.1f} deg below the horizon "
            f"(at least {MIN_DEPRESSION_DEG} needed): reduce the tilt or the field of view"
        )
    return np.linalg.inv(ground_to_image(camera, pose))


def apply_homography(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 2) points through a 3x3 homography."""
    points = np.asarray(points, dtype=float)
    mapped = np.column_stack([points, np.ones(len(points))]) @ matrix.T
    return mapped[:, :2] / mapped[:, 2:3]


def footprint(camera: Camera, pose: Pose) -> np.ndarray:
    """Ground (east, north) of the image corners, in the order of :meth:`Camera.corners_px`."""
    return apply_homography(image_to_ground(camera, pose), camera.corners_px())


def homography_jacobian(matrix: np.ndarray, point: np.ndarray) -> np.ndarray:
    """2x2 derivative of a homography at one point: how a small step there is stretched."""
    x, y = point
    num = matrix[:2, :2] @ np.array([x, y]) + matrix[:2, 2]
    den = matrix[2, 0] * x + matrix[2, 1] * y + matrix[2, 2]
    return (matrix[:2, :2] * den - np.outer(num, matrix[2, :2])) / den**2


def gsd_at_centre(camera: Camera, pose: Pose) -> float:
    """Ground sample distance at the image centre: the square root of the ground area one pixel
    covers there, which for a tilted camera mixes the stretched and unstretched directions."""
    centre = np.array([camera.width_px / 2.0, camera.height_px / 2.0])
    jacobian = homography_jacobian(image_to_ground(camera, pose), centre)
    return math.sqrt(abs(np.linalg.det(jacobian)))
