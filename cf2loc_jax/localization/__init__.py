"""Localizing with a trained run: load it, stage 1 (encode, sample, pick modes) and stage 2
(refine the candidates) for one photo at a time (:mod:`.inference`). Below: weights, models."""
