"""Co-simulation: the block diagram of a scenario as FMU instances (:mod:`.system`), the fmpy
master (:mod:`.master`) and its recorders (:mod:`.recorder`), SSP export and import
(:mod:`.ssp`), the whole system as one container FMU (:mod:`.container`), other masters
(:mod:`.interop`), the exit guard for pythonfmu FMUs without their own (:mod:`.fmu_exit`)
and building the FMUs (:mod:`.build`)."""
