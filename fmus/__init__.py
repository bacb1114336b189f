"""pythonfmu adapters: one ``*_fmu.py`` script per FMU on the shared base
:class:`fmus.base.FormationSlave`, and :mod:`fmus.build` to build them.

Kept free of imports: this package is bundled into every FMU, and the FMU's
slave module imports :mod:`fmus.base` from it.
"""
