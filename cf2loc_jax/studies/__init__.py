"""Experiments over the method: the ablation tables (:mod:`.ablate`, trains and evaluates) and the
look inside stage 1 (:mod:`.diagnose`). The top library layer."""
