#!/bin/bash
# One quadstep run over several nodes with Slurm. jax.distributed reads the layout from Slurm,
# so quadstep.train takes no process flags here. On CPU nodes: one task per node (it uses
# every core it is given). On GPU nodes: one task per GPU (JAX's Slurm detection gives each
# task the GPU of its SLURM_LOCALID). Submit with: sbatch experiments/slurm.sh
#SBATCH --job-name=quadstep
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=01:00:00
##SBATCH --gpus-per-node=4          # on GPU nodes, with --ntasks-per-node=4 (uv sync --extra cuda)
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
OUT=${OUT:-runs/slurm-$SLURM_JOB_ID}   # on a filesystem every node shares (process 0 writes it)
# a population that splits over every node's devices; more starts per genome than the default
srun --kill-on-bad-exit=1 uv run --frozen python -m quadstep.train \
    --out "$OUT" --population 1024 --set rollout.n_starts=8 "$@"
# continue it after a failure: OUT=runs/slurm-JOBID sbatch experiments/slurm.sh --resume runs/slurm-JOBID
