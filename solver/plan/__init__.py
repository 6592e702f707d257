"""Plans from a table: the scoring of controls, the feedback rule and its control search, the
rollouts, the polish strategy (``strategy``: which plans ``solver.nlp`` polishes, and how), the
relative table's frames and the request-level ``plan`` and ``control``. Imports
``solver.model``, ``solver.dp`` and ``solver.nlp``."""
