"""Measuring: query loops over a split (:mod:`.evaluate`), recalls and intervals (:mod:`.metrics`),
the F3Loc ray-matching baseline (:mod:`.raymatch`), figures and pictures (:mod:`.figures`,
:mod:`.plots`, :mod:`.viz`). Below: localization."""
