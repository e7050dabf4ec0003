"""Converters from the formats users arrive with to the vdp_jax RLDS schema.

    python -m vdp_jax.convert libero --src=LIBERO/libero_spatial --dst=data/libero_spatial
    python -m vdp_jax.convert maniskill --src=trajectory.rgb.pd_ee_delta_pose.h5 --dst=data/pick_cube
    python -m vdp_jax.convert openvla_rlds --src=modified_libero_rlds/libero_10_no_noops --dst=data/libero_10

Each converter module offers ``convert(src, dst, ...) -> (WriteSummary, ConversionStats)`` and
``iter_episodes(...)`` (validated schema episodes, for custom pipelines).
"""

from vdp_jax.convert.common import ConversionError, ConversionStats

SOURCES = ("libero", "maniskill", "openvla_rlds")

__all__ = ["ConversionError", "ConversionStats", "SOURCES"]
