"""Spherical projection of LiDAR scans to range / intensity / height panoramas."""

from mf360.projection.spherical import Panorama, SphericalProjection

__all__ = ["Panorama", "SphericalProjection"]
