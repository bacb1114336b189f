"""Studies of many runs: one executor (:mod:`.executor`: a local process pool, or Dask through
:mod:`.cluster`) writing one run folder per run (:mod:`.run_folder`), used by the paper's study
(:mod:`.report`) and by batch sweeps (:mod:`.sweep`)."""
