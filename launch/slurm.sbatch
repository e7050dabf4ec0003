#!/usr/bin/env bash
# Multi-node, multi-GPU training on SLURM: one process per GPU, all running the same entry point.
#
#   sbatch launch/slurm.sbatch python -m vdp_jax.train --config=configs/libero.py:spatial \
#       --workdir=/shared/runs/libero_spatial
#   sbatch --nodes=4 launch/slurm.sbatch python -m vdp_jax.train ...        # 32 GPUs
#   python launch/sweep.py ... --mode=print --launcher='sbatch launch/slurm.sbatch' | bash
#
# Each task gets one GPU (--gpus-per-task=1) and runs the command through launch/multihost.py
# --task, which adds --config.distributed=True: jax.distributed.initialize() then reads the
# coordinator address, the process count and this process's id from SLURM's environment (the
# test suite runs this script with launch/multihost.py --emulate=slurm standing in for srun). Every process feeds its own slice of the global batch
# (vdp_jax.data.loader), the mesh spans all GPUs of all nodes. The workdir must be on a shared
# filesystem: orbax writes one checkpoint from all processes, and a requeued job resumes from it.
# SLURM sends SIGTERM before the time limit / on preemption (--signal), the run saves and exits,
# and --requeue starts it again from that checkpoint.
#SBATCH --job-name=vdp_jax
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=12
#SBATCH --mem=0
#SBATCH --time=48:00:00
#SBATCH --signal=TERM@300
#SBATCH --requeue
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
if [ "$#" -eq 0 ]; then
  echo "usage: sbatch launch/slurm.sbatch python -m vdp_jax.train --config=... --workdir=..." >&2
  exit 2
fi
cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"
# Activate the project's environment if it exists (launch/install.sh creates ./.venv).
if [ -f .venv/bin/activate ]; then
  # shellcheck disable=SC1091
  source .venv/bin/activate
fi
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9}"
# --kill-on-bad-exit: one crashed process stops the others instead of leaving them blocked in a
# collective. SIGTERM is forwarded by srun to every task.
srun --kill-on-bad-exit=1 python launch/multihost.py --task -- "$@"
