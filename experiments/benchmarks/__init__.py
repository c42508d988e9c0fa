"""The benchmarks: measuring tools of the simulator's and the tuner's speed (``python -m
experiments.benchmarks.NAME``); README.md in this folder says what each measures, its command and its
committed JSON. Every time is taken by one timer, ``experiments.benchmarks._timer``."""
