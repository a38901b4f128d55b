"""Training both stages: the pure, sharded, donated update step, the loop, validation and
checkpoints (:mod:`.train`). Below: evaluation (validation runs its query loop)."""
