"""pythonfmu adapters: one ``*_fmu.py`` script per FMU on the shared base
:class:`fmus.base.FormationSlave`; :mod:`fmus.host`, what an FMU does for its host (says
what is missing, guards the process exit); :mod:`fmus.build` builds them, bundling each
FMU's own copy of its code (:mod:`fmus.bundle`) and its description (:mod:`fmus.describe`).

Kept free of imports: an FMU's entry script imports :mod:`fmus.host` from this package
before anything else.
"""
