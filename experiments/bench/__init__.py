"""The benchmark's parts: run configs, the step and budget comparisons, the renderer study
and the reports. `python -m experiments.benchmark` is the entry point."""
