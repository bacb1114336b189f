"""Benchmarks that print numbers: ``formation bench`` (:mod:`.bench`), its CasADi + IPOPT
reference NMPC (:mod:`.ipopt`) and the sweep's speed-up with its workers (:mod:`.sweep_bench`)."""
