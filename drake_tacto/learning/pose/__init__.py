"""Offline in-hand yaw estimation from tactile modules (thesis chapter 2).

Pipeline, one module per step (import from the submodules; this package imports nothing
at import time, so ``import drake_tacto.learning.pose`` does not pull in torch):

- :mod:`.dataset` — the run file format (``.npz``, one file per run): write, read, validate.
- :mod:`.align` — camera / barometer / MARG alignment onto one barometer-rate timeline.
- :mod:`.windows` — sliding windows ending at each camera label; the train-fold standardizer.
- :mod:`.models` — thesis LSTM, a compact GRU, ridge and linear regression; training,
  cost figures (parameters, FLOPs, latency) and safetensors save/load.
- :mod:`.evaluate` — rolling-basis cross-validation, the window sweep, tables and plots.
- :mod:`.importer` — real recordings (CSV per topic, ROS 1/2 bags) into the run format.
- :mod:`.synthetic` — a toy run generator for tests and smoke runs (not a physics model).
"""
