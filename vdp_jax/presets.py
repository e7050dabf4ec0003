"""Model and training presets: every field of a vdp_jax config, with its default (plain ConfigDicts).

`model_config(size)` returns the VolumeDP model fields; task configs (libero.py, maniskill.py,
mjx.py) start from it and override bounds, cameras and image size.

Sizes:
  paper: Sec. IV-A of the paper: 256x256 images, two frames (t, t-1), 40^3 voxels, C = 32,
         N = 200 spatial tokens projected to 512, 100 DDPM steps.
  tiny:  a CPU-sized model for tests and smoke runs (same code paths, small shapes).
"""

import ml_collections

from vdp_jax import workspaces


# Model fields that choose how the model is computed, not what it computes: the same parameters
# and the same values (tests/test_deformable_pallas.py, tests/test_token_pooling.py,
# tests/test_tokens.py), so a run may resume with another choice, e.g. continue on a GPU with the
# Pallas kernels, or on a GPU with cuDNN's 3D convolutions after CPU training.
IMPLEMENTATION_FIELDS = (
  "model.volume.sampler",
  "model.volume.remat",
  "model.tokens.pooling",
  "model.tokens.conv3d",
)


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
  c.volume.bounds = workspaces.LIBERO_TABLE
  c.volume.num_heads = 4
  c.volume.num_points = 4
  c.volume.num_layers = 1
  c.volume.ffn_dim = 64
  c.volume.remat = False  # recompute each volume layer in the backward pass (pays with >= 2 layers)
  # Sample the deformable attention this many batch elements at a time (None: whole batch).
  # Trades memory for time: 8 at batch 64 saves about 10 GiB for about 4% more time (BENCHMARKS.md,
  # "Volume encoder memory").
  c.volume.attention_batch_chunk = ml_collections.FieldReference(None, field_type=int)
  # Bilinear-sampling formulation of the deformable attention (vdp_jax/models/volume.py SAMPLERS):
  # "gather" (one gather of the 4 corner rows), "stacked" (one row of a corner-stacked table,
  # float32 scatter-add in a custom VJP), "fused" (sampling and the sum over views and points
  # as one op with a custom VJP: no sample-sized tensors) or "pallas" (that op as Pallas kernels,
  # samples kept on chip; vdp_jax/ops/deformable_pallas.py); same values, the speed is a bench/
  # question (BENCHMARKS.md).
  c.volume.sampler = "gather"

  c.tokens = ml_collections.ConfigDict()
  c.tokens.num_tokens = 200  # N
  c.tokens.hidden = 64
  c.tokens.num_conv_layers = 2
  # Cubic kernel of the 3D convolutions, and of the last one (the N logits). The paper gives
  # neither; the 3^3 logit head is 80% of the model's FLOPs at N = 200 (BENCHMARKS.md).
  c.tokens.kernel = 3
  c.tokens.logit_kernel = 3
  # "xla": softmax weights materialised (the reference); "pallas": streamed softmax, pooling and the
  # aux BCE's coverage without (B, N, V) float32 weights (vdp_jax/ops/token_pooling.py). Same values.
  c.tokens.pooling = "xla"
  # "xla": the native 3D convolution (cuDNN on GPUs); "stacked2d": the same convolution as one 2D
  # convolution over k stacked slices, about 4x faster on XLA:CPU (vdp_jax/models/tokens.py
  # StackedConv3D). Same parameters and values.
  c.tokens.conv3d = "xla"
  c.tokens.aux_weight = 0.1  # weight of the auxiliary BCE on the token weights (Sec. III-B)
  c.tokens.aux_radius = 0.04  # metres around the eef / gripper-change points marked positive
  # Not in the paper: (x, y, z) metres in the end-effector frame of a rigidly held tool's working
  # end, marked positive too (tokens.tool_point); () marks the eef and gripper changes only.
  # Hook Cube's hook segment is at (0.2, 0.04, 0.0), Poke Cube's peg tip at (0.119, 0.0, 0.0).
  c.tokens.aux_tool_offset = ()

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

  # The method `vdp_jax.models.make_policy` builds (vdp_jax.models.METHODS):
  # "volumedp" (the paper), "diffusion_policy" (Chi et al.: ResNet-18 GN + spatial softmax, U-Net-1D
  # with FiLM), "dit_block_policy" (Dasari et al.: image tokens, transformer encoder, DiT decoder)
  # or "bc" (deterministic regression of the action chunk on the VolumeDP encoder).
  c.method = "volumedp"
  # Ablations of the paper's Table IV, all on the VolumeDP code path (defaults = the full model).
  c.ablation = ml_collections.ConfigDict()
  # (b) "image": the 2D feature maps, not the volume, go into the same token generator (same N).
  c.ablation.representation = "volume"  # "volume" | "image"
  # (c) "random": N voxels drawn at random; (d) "coarse": every voxel of a coarsened grid
  # (ablation.coarse_grid); (e) "depth": the N voxels holding the most points of the unprojected
  # ground-truth depth (policy observation key "depth" (B, T, Ncam, H, W) metres, stacked from
  # depth_<cam>); "learned": the token learner (Sec. III-B).
  c.ablation.token_selection = "learned"  # "learned" | "random" | "coarse" | "depth"
  c.ablation.coarse_grid = (10, 10, 10)  # must divide volume.grid_shape (e.g. (3, 3, 3) for 6^3)
  c.ablation.random_seed = 0  # seed of the fixed random voxel set of "random"
  # (g) "concat": all tokens concatenated into one conditioning vector of a single-token decoder;
  # (h) "conv": 3D convolutions compress the volume into one token (text and proprio folded into
  # it as in "concat"); "multi_token": the paper.
  c.ablation.conditioning = "multi_token"  # "multi_token" | "concat" | "conv"
  # (f) no auxiliary supervision is tokens.aux_weight = 0.
  # Baselines (vdp_jax/models/methods/baselines.py), at Diffusion Policy's image-config sizes. U-Net-1D of
  # method "diffusion_policy"; its step embedding: 256 as in DP's ConditionalUnet1D default and
  # robomimic / DROID (DP's hybrid image yaml uses 128).
  c.unet = ml_collections.ConfigDict()
  c.unet.down_dims = (512, 1024, 2048)  # action_horizon must be a multiple of 2 ** (levels - 1)
  c.unet.kernel_size = 5
  c.unet.n_groups = 8
  c.unet.step_embed_dim = 256
  # 2D image encoders of both baselines: ResNet-18 GN (backbone.width) at the full stride 32;
  # Diffusion Policy: spatial softmax keypoints -> feature_dim per camera; DiT-Block Policy: one
  # token per feature-map cell, projected to decoder.width (the reference's token_dim = hidden_dim).
  c.image_encoder = ml_collections.ConfigDict()
  c.image_encoder.output_stride = 32
  c.image_encoder.spatial_softmax_keypoints = 32
  c.image_encoder.feature_dim = 64

  if size == "paper":
    pass
  elif size == "tiny":
    c.image_hw = (32, 32)
    c.backbone.channels = 16
    c.backbone.width = 16
    c.volume.grid_shape = (6, 6, 6)
    c.ablation.coarse_grid = (3, 3, 3)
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
    c.unet.down_dims = (16, 32, 64)
    c.unet.step_embed_dim = 16
    c.image_encoder.output_stride = 8  # 4x4 maps of 32x32 images (stride 32 would leave 1x1)
    c.image_encoder.spatial_softmax_keypoints = 8
    c.image_encoder.feature_dim = 16
  else:
    raise ValueError(f"model_config: unknown size {size!r}; expected 'paper' or 'tiny'")
  return c


def train_config(size: str = "paper") -> ml_collections.ConfigDict:
  """Every field `python -m vdp_jax.train` reads, with the model of `model_config(size)`.

  Task configs (libero.py, maniskill.py, mjx.py) fill data paths, cameras and bounds, then lock.
  Optimiser defaults follow Diffusion Policy (AdamW 1e-4, betas (0.95, 0.999), 500 warmup
  steps, cosine decay, EMA with power 0.75), the recipe the paper's baselines share.
  """
  c = ml_collections.ConfigDict()
  c.model = model_config(size)
  c.seed = 0
  # Fine-tuning: 'DIR[@STEP]' (a run's workdir or checkpoints directory) starts from that
  # checkpoint's EMA parameters (vdp_jax.train.init_from_checkpoint); "" starts from scratch.
  c.init_from = ""
  c.batch_size = 64  # global, all hosts together
  # Micro-batches per update, accumulated inside the jitted step: one update of batch_size
  # samples with the activation memory of batch_size / grad_accum (vdp_jax.trainer).
  c.grad_accum = 1
  c.total_steps = 100_000

  c.data = ml_collections.ConfigDict()
  c.data.paths = ("",)  # RLDS dataset directories (vdp_jax.data.rlds); a mixture when several
  c.data.weights = ()  # mixture weights, one per path; empty: equal
  c.data.cameras = ("",)  # camera names in the Ncam order; must match model.num_cameras
  c.data.augment = "shift"  # "none" | "shift" (DrQ random shift) | "crop"
  c.data.shift_pad = 8
  c.data.crop_scale = 0.9
  c.data.max_aux_points = 8
  c.data.num_workers = 4
  c.data.worker_type = "thread"  # "thread" | "process" (many-core hosts)
  c.data.prefetch_batches = 2
  c.data.shuffle_window_episodes = 64
  c.data.norm_stats_cache = ""  # directory of cached min/max statistics; "" = ~/.cache/vdp_jax
  # Refuse datasets whose stored volume bounds (episode metadata) differ from model.volume.bounds:
  # a volume over another box misses part of the scene the data was made for.
  c.data.check_bounds = True

  c.optim = ml_collections.ConfigDict()
  c.optim.lr = 1e-4  # peak learning rate (at optim.lr_reference_batch, see lr_scaling)
  # How the peak rate follows batch_size: "none" (lr as given), "linear" (lr * B / B0, Goyal et
  # al. for SGD) or "sqrt" (lr * sqrt(B / B0), the usual rule for Adam), B0 = lr_reference_batch.
  c.optim.lr_scaling = "none"
  c.optim.lr_reference_batch = 64
  c.optim.warmup_steps = 500
  c.optim.end_lr_ratio = 0.0  # cosine decays to lr * end_lr_ratio at total_steps
  c.optim.b1 = 0.95
  c.optim.b2 = 0.999
  c.optim.eps = 1e-8
  c.optim.weight_decay = 1e-3  # not applied to biases and normalisation scales (ndim < 2)
  c.optim.grad_clip = 1.0  # global-norm clipping; 0 disables

  c.ema = ml_collections.ConfigDict()
  # decay_k = min(max_decay, 1 - (1 + k) ** -power): diffusers' EMAModel, used by Diffusion Policy.
  c.ema.power = 0.75
  c.ema.max_decay = 0.9999

  c.sharding = ml_collections.ConfigDict()
  c.sharding.fsdp = False  # shard parameters and optimiser state over the data axis too
  c.sharding.fsdp_min_size = 2**14  # arrays smaller than this stay replicated under FSDP

  c.checkpoint = ml_collections.ConfigDict()
  c.checkpoint.every = 1000  # steps between saves (also saved at the end and on SIGTERM)
  c.checkpoint.keep = 3  # most recent checkpoints kept
  c.checkpoint.keep_best = 1  # best checkpoints kept in addition, by best_metric
  c.checkpoint.best_metric = "train/loss"  # or "eval/<task>/success_rate" when evaluating
  c.checkpoint.best_mode = "min"  # "min" | "max"
  c.checkpoint.async_save = True

  c.eval = ml_collections.ConfigDict()
  c.eval.every = 0  # steps between MJX closed-loop evaluations; 0 disables
  c.eval.task = ""  # vdp_jax.envs task name
  c.eval.episodes = 16  # parallel environments (one batch)
  c.eval.episode_length = 0  # control steps per episode; 0: the task's default_episode_length
  c.eval.replan_every = 8  # actions executed from each predicted chunk
  c.eval.num_inference_steps = 10  # DDIM steps used in evaluation (training-time speed)
  c.eval.sampler = "ddim"
  c.eval.videos = 2  # rollouts written as GIF per evaluation
  c.eval.seed = 0

  c.log_every = 50
  c.progress = True  # tqdm bar with ETA on process 0
  c.distributed = False  # join a multi-process run (vdp_jax.distributed; launch/multihost.py)
  # A process silent this long counts as dead, and every other one aborts naming it.
  c.distributed_heartbeat_s = 100
  c.transfer_guard = "disallow"  # jax_transfer_guard around the train step: no hidden copies
  return c


def parse_variant(arg: str | None, known: set[str]) -> tuple[str, set[str]]:
  """'spatial,runlocal' -> ('spatial', {'runlocal'}); the name comes first, flags after.

  Flags: `tiny` (CPU-sized model, same code paths) and `runlocal` (tiny model plus a short run
  with small batches, for a smoke test). Unknown names or flags raise ValueError naming them.
  """
  parts = [p.strip() for p in (arg or "").split(",") if p.strip()]
  if not parts:
    raise ValueError(f"config variant: expected one of {sorted(known)} (optionally ',tiny' or ',runlocal')")
  name, flags = parts[0], set(parts[1:])
  if name not in known:
    raise ValueError(f"config variant {name!r}: expected one of {sorted(known)}")
  unknown = flags - {"tiny", "runlocal"}
  if unknown:
    raise ValueError(f"config variant {arg!r}: unknown flags {sorted(unknown)}; expected 'tiny', 'runlocal'")
  if "runlocal" in flags:
    flags.add("tiny")
  return name, flags


def apply_cpu_recipe(c: ml_collections.ConfigDict) -> None:
  """The 2-core CPU recipe of the CPU-budget Table II runs (RESULTS.md), on a `train_config("tiny")`:
  64x64 images, a 12^3 volume, 16 tokens, a 4-block width-128 decoder, the token learner's 3D
  convolutions in their CPU form (tokens.conv3d), batch 16, 2000 steps at lr 1e-3 after 200 warm-up
  steps, shift augmentation. The MJX and the ManiSkill3 configs share it, so the two backends'
  tables train the same models; the MJX quickstart starts from it and trades voxels for steps
  (configs/mjx.py).

  12^3 voxels rather than 10^3: on MJX Poke Cube at 3000 steps 20.3% against 6.2% on the same seed
  (RESULTS.md), for 1.3x the step's FLOPs."""
  c.model.image_hw = (64, 64)
  c.model.volume.grid_shape = (12, 12, 12)
  c.model.tokens.num_tokens = 16
  c.model.decoder.width = 128
  c.model.decoder.depth = 4
  c.model.diffusion.num_train_steps = 100
  c.model.tokens.conv3d = "stacked2d"  # XLA:CPU's native 3D convolution is ~4x slower
  c.batch_size = 16
  c.total_steps = 2000
  c.optim.lr = 1e-3
  c.optim.warmup_steps = 200
  c.data.num_workers = 2
  c.data.augment = "shift"
  c.data.shift_pad = 4
  c.log_every = 50
  c.checkpoint.every = 500


def apply_runlocal(c: ml_collections.ConfigDict) -> None:
  """Shrinks a run to a CPU smoke test: few steps, small batches, frequent logs and saves."""
  c.batch_size = 4
  c.total_steps = 20
  c.log_every = 5
  c.optim.warmup_steps = 5
  c.checkpoint.every = 10
  c.data.num_workers = 0
  c.data.shuffle_window_episodes = 8
  c.eval.episodes = 4
  c.eval.num_inference_steps = 4
