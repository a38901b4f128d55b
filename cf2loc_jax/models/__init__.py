"""The networks and their samplers, as pure functions of (params, inputs): the encoders, the
stage-1 pose denoiser and composite model, the diffusion schedule and DDIM sampler, the SE(2) KDE,
the stage-2 crops and dense refiner, and :mod:`.experiment` (typed views of a config: which model,
which data). Below: core, floorplan, data."""
