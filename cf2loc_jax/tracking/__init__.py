"""Sequential localization: CF2Loc's particles tracked over frames with odometry
(:mod:`.particle`), the F3Loc-style histogram filter baseline (:mod:`.histogram`), running both
over a split's sequences (:mod:`.run`) and scoring them (:mod:`.evaluate`). Below: evaluation,
localization, data."""
