"""vdp_jax: VolumeDP (volumetric diffusion policy) in JAX/Flax.

Paper: "VolumeDP: Modeling Volumetric Representation for Manipulation Policy Learning".
Module map: geometry (Eq. 1-2), ops.sampling (bilinear sampling), models.* (Sec. III),
diffusion (Sec. III-C, Eq. 4); equations and sections are those of the VolumeDP paper, the design
is in docs/design.md.
"""

__version__ = "0.1.0"
