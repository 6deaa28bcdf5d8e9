"""Evaluation on the TaskGrasp protocol.

* :mod:`grim.eval.metrics` -- average precision (scikit-learn's semantics), GRIM's mAP over
  object-task pairs, TaskGrasp/GraspGPT's pooled instance / class / task mAP, the seeded random
  baseline. Pure functions, no I/O.
* :mod:`grim.eval.taskgrasp` -- the official dataset layout: label files, shipped splits,
  ``misc.pkl``, held-out settings.
* :mod:`grim.eval.records` -- the method names, :class:`~grim.eval.records.PairScore` and the
  scorer protocol, shared by the runner and the scorers.
* :mod:`grim.eval.runner` -- scores every test pair of a split/fold with a scorer, in worker
  processes, cached per object so that an interrupted run resumes.
* :mod:`grim.eval.scorers` -- GRIM and its ablations as scorers (the GRIM pipeline).
* :mod:`grim.eval.report` -- JSON, Markdown (beside the paper's numbers) and precision-recall
  plots; the plots need matplotlib (the ``eval`` extra).
"""
