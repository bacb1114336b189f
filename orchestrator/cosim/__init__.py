"""Co-simulation: the block diagram of a scenario as FMU instances (:mod:`.system`), the fmpy
master (:mod:`.master`) and its recorders (:mod:`.recorder`), SSP export and import
(:mod:`.ssp`), other masters (:mod:`.interop`), the pythonfmu exit guard (:mod:`.fmu_exit`)
and building the FMUs (:mod:`.build`)."""
