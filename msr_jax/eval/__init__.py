"""Evaluation of the trained policies: the paper's success rate, J(π) and continuity metrics.

- `evaluator`: the batched evaluation the run loop drives (`Evaluator`), compiled beside training.
- `metrics`: the metrics it shares with the reference path, defined once.
- `reference`: the slow reference path, plain pure functions; the tests' oracle.
- `plots`: the adjacent-goal heatmaps (Fig. 1) and the training curves.

Nothing is imported here, so each module pulls in only what it needs (matplotlib for plots).
"""
