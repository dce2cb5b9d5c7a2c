"""The benchmark's parts: run configs, the step and budget comparisons, the curves' arithmetic
(curves.py), the renderer study and the reports. `python -m experiments.benchmark` is the entry point."""
