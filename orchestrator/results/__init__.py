"""Results of one run: the metrics of its trajectories (:mod:`.metrics`) and its figure (:mod:`.plots`)."""
