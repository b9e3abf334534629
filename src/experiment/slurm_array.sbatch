#!/bin/bash
# marie-gpu sweep: one Slurm array task per unfinished run of {{SWEEP_DIR}}.
# Edit freely (copy it and pass --slurm-template FILE); `marie-gpu sweep` fills the placeholders in double braces.
#SBATCH --job-name={{JOB_NAME}}
#SBATCH --array={{ARRAY}}
#SBATCH --cpus-per-task={{CPUS}}
#SBATCH --time={{TIME}}
#SBATCH --output={{SWEEP_DIR}}/slurm/%A_%a.out
#SBATCH --open-mode=append
#SBATCH --requeue
# Slurm's warning before the time limit: the run checkpoints and exits 75, and is requeued below.
#SBATCH --signal=USR1@{{WARN_SECONDS}}
{{EXTRA_DIRECTIVES}}
set -u
# The task reads SLURM_ARRAY_TASK_ID and becomes `marie-gpu train --resume-or-start RUN_DIR ...`, so the signals
# Slurm sends to the step (scancel --signal, --signal above, preemption) reach the training process itself.
srun --ntasks=1 "{{EXE}}" --adapter {{ADAPTER}} --threads {{CPUS}} sweep-task "{{SWEEP_DIR}}"
code=$?
if [ "$code" -eq 75 ]; then
    # Stopped at a checkpoint by a signal (preemption, time limit, scancel --signal): go back in the queue.
    scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
fi
exit "$code"
