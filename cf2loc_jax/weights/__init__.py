"""Weights in and out: orbax run checkpoints (:mod:`.checkpoints`), the `torch.save` reader
(:mod:`.torch_checkpoint`), the official key tables (:mod:`.keys`) and the importer of the released
checkpoints (:mod:`.convert`). Below: models."""
