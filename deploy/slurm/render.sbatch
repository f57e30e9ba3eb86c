#!/bin/bash
# Renders one simgap training set as a Slurm job array: task k renders shard k
# (`--shard auto` reads SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT and
# SLURM_ARRAY_TASK_MIN) into $OUT/shard-KKKK-of-NNNN, resuming after preemption.
#   sbatch deploy/slurm/render.sbatch
# then, when all tasks are done:
#   simgap merge "$OUT"/shard-* --out "$OUT-merged"
# With simgap installed on the nodes this runs as is; with the image of
# deploy/image/build.sh instead, convert it once for Apptainer/Singularity
#   apptainer build simgap.sif oci-archive://target/image/simgap-0.1.0.oci.tar
# and set SIMGAP="apptainer exec simgap.sif simgap" before sbatch.
#SBATCH --job-name=simgap-render
#SBATCH --array=0-7
#SBATCH --cpus-per-task=4
#SBATCH --mem=8G
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --output=logs/simgap-render-%A_%a.out
set -euo pipefail
SCENE=${SCENE:-scenes/office_corridor.toml}
OUT=${OUT:-datasets/corridor-v1}
export LP_NUM_THREADS=${SLURM_CPUS_PER_TASK:-2}
SIMGAP=${SIMGAP:-simgap}
srun $SIMGAP render "$SCENE" --poses places --per-class 360 --size 512x512 --seed 1 \
    --shard auto --resume --jobs 2 --with depth,masks --format webdataset --out "$OUT"
