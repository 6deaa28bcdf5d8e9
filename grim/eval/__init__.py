"""Evaluation on the TaskGrasp protocol: metrics (pure), the dataset reader, the runner and the
report. :mod:`grim.eval.metrics` and :mod:`grim.eval.taskgrasp` need nothing beyond the core
dependencies; :mod:`grim.eval.report` draws plots with matplotlib (the ``eval`` extra)."""
