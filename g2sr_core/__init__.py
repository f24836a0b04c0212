"""G2SR core: detect-track-triangulate metric Gaussian surfels from 2-3 posed RGB views.

Tensor in, tensor out, batched over splats. Conventions: ``g2sr_core/CONVENTIONS.md``.
Never imports rclpy.
"""
from g2sr_core.types import Camera, Splats2D, Surfels

__all__ = ["Camera", "Splats2D", "Surfels"]
