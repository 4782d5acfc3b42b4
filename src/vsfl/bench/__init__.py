"""Benchmarks behind `vsfl bench ...`: each measures vsfl and its reference in the same process
and reports the figure, the reference and their ratio, with the machine named."""
