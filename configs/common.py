"""Shared defaults for every vdp_jax config (big_vision style: plain ConfigDicts).

`model_config(size)` returns the VolumeDP model fields; task configs (libero.py, maniskill.py,
mjx.py) start from it and override bounds, cameras and image size.

Sizes:
  paper: Sec. IV-A of the paper: 256x256 images, two frames (t, t-1), 40^3 voxels, C = 32,
         N = 200 spatial tokens projected to 512, 100 DDPM steps.
  tiny:  a CPU-sized model for tests and smoke runs (same code paths, small shapes).
"""

import ml_collections


def model_config(size: str = "paper") -> ml_collections.ConfigDict:
  """VolumeDP model fields; every size is a config field (paper Sec. III, IV-A)."""
  c = ml_collections.ConfigDict()
  c.image_hw = (256, 256)  # (H, W) every camera image must have; checked at trace time
  c.num_cameras = 1
  c.obs_horizon = 2  # frames t-1, t (oldest first)
  c.action_horizon = 16  # predicted chunk length
  c.action_dim = 7
  c.state_dim = 8
  c.text_dim = 384  # all-MiniLM-L6-v2 sentence embedding width

  c.backbone = ml_collections.ConfigDict()
  c.backbone.channels = 32  # C of the paper
  c.backbone.output_stride = 8
  c.backbone.width = 64  # ResNet-18 stem width

  c.volume = ml_collections.ConfigDict()
  c.volume.grid_shape = (40, 40, 40)
  # Task-specific (Sec. III-A): a cuboid around the objects and the end effector. This default is
  # LIBERO's table-top workspace in robosuite world coordinates (metres); task configs override.
  c.volume.bounds = ((-0.3, -0.3, 0.85), (0.3, 0.3, 1.25))
  c.volume.num_heads = 4
  c.volume.num_points = 4
  c.volume.num_layers = 1
  c.volume.ffn_dim = 64
  c.volume.remat = False

  c.tokens = ml_collections.ConfigDict()
  c.tokens.num_tokens = 200  # N
  c.tokens.hidden = 64
  c.tokens.num_conv_layers = 2
  c.tokens.aux_weight = 0.1  # weight of the auxiliary BCE on the token weights (Sec. III-B)
  c.tokens.aux_radius = 0.04  # metres around the eef / gripper-change points marked positive

  c.decoder = ml_collections.ConfigDict()
  c.decoder.width = 512
  c.decoder.depth = 6
  c.decoder.num_heads = 8
  c.decoder.mlp_ratio = 4

  c.diffusion = ml_collections.ConfigDict()
  c.diffusion.num_train_steps = 100
  c.diffusion.beta_schedule = "squaredcos_cap_v2"
  c.diffusion.sampler = "ddpm"  # or "ddim"
  c.diffusion.num_inference_steps = 100
  c.diffusion.clip_sample = True

  c.dtype = "float32"  # compute dtype; "bfloat16" keeps float32 master weights

  if size == "paper":
    pass
  elif size == "tiny":
    c.image_hw = (32, 32)
    c.backbone.channels = 16
    c.backbone.width = 16
    c.volume.grid_shape = (6, 6, 6)
    c.volume.num_heads = 2
    c.volume.num_points = 2
    c.volume.ffn_dim = 32
    c.tokens.num_tokens = 8
    c.tokens.hidden = 16
    c.decoder.width = 64
    c.decoder.depth = 2
    c.decoder.num_heads = 4
    c.decoder.mlp_ratio = 2
    c.action_horizon = 8
  else:
    raise ValueError(f"model_config: unknown size {size!r}; expected 'paper' or 'tiny'")
  return c
