"""Running a training: a run's model side (run.py), the trainer and its hooks, the compiled
step, checkpoints, the run folder and its lock, precision, summaries, devices."""
