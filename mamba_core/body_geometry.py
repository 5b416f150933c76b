"""Planar snake kinematics: link poses and the centre of mass from the head pose and joint angles.

Links are numbered 1..N from tail to head (array index 0..N-1); the head is link N. Joint angles
are phi_i = theta_i - theta_{i+1}, so theta_i = theta_N + sum_{j >= i} phi_j. All links have the
same length and mass, so the CM is the mean of the link centres. The lab computed the CM from the
head-marker pose exactly this way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinkPoses:
    """Centres (N x 2) and world angles (N) of all links, tail first, and the CM."""

    centers: np.ndarray
    angles: np.ndarray

    @property
    def cm(self) -> np.ndarray:
        cm: np.ndarray = self.centers.mean(axis=0)
        return cm

    @property
    def head_center(self) -> np.ndarray:
        head: np.ndarray = self.centers[-1]
        return head

    @property
    def heading(self) -> float:
        return float(self.angles[-1])


def link_angles(heading: float, joint_angles: np.ndarray) -> np.ndarray:
    """theta_1..theta_N (tail first) from theta_N and phi_1..phi_{N-1}."""
    phi = np.asarray(joint_angles, dtype=float)
    suffix = np.cumsum(phi[::-1])[::-1]  # sum_{j >= i} phi_j
    return np.append(heading + suffix, heading)


def head_center_from_marker(marker_xy: np.ndarray, heading: float, offset: tuple[float, float]) -> np.ndarray:
    """Head link centre from the mocap body origin and its offset in the head-link frame."""
    c, s = np.cos(heading), np.sin(heading)
    ox, oy = offset
    center: np.ndarray = np.asarray(marker_xy, dtype=float) - np.array([c * ox - s * oy, s * ox + c * oy])
    return center


def marker_from_head_center(center_xy: Sequence[float], heading: float,
                            offset: tuple[float, float]) -> tuple[float, float]:
    """Inverse of :func:`head_center_from_marker`: where the mocap body origin is (plain floats: the
    simulated QTM places it at every capture)."""
    c, s = math.cos(heading), math.sin(heading)
    ox, oy = offset
    return float(center_xy[0]) + (c * ox - s * oy), float(center_xy[1]) + (s * ox + c * oy)


def links_from_head(head_center: np.ndarray, heading: float, joint_angles: np.ndarray, link_length: float) -> LinkPoses:
    """All link poses, walking from the head link centre towards the tail."""
    theta = link_angles(heading, joint_angles)
    half = 0.5 * link_length
    direction = np.column_stack((np.cos(theta), np.sin(theta)))
    # Centre i = centre i+1 - half*(dir_{i+1} + dir_i): joints sit between adjacent link ends.
    steps = half * (direction[1:] + direction[:-1])
    offsets = np.vstack((np.cumsum(steps[::-1], axis=0)[::-1], np.zeros((1, 2))))
    centers = np.asarray(head_center, dtype=float) - offsets
    return LinkPoses(centers=centers, angles=theta)


def estimate_links(
    marker_xy: np.ndarray,
    heading: float,
    joint_angles: np.ndarray,
    link_length: float,
    marker_offset: tuple[float, float] = (0.0, 0.0),
) -> LinkPoses:
    """The estimator: link poses and CM from one head-marker pose and the measured joint angles."""
    head = head_center_from_marker(marker_xy, heading, marker_offset)
    return links_from_head(head, heading, joint_angles, link_length)
