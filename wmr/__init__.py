"""Pure NumPy core of the formation-control component set.

One source of truth for the physics and geometry: the robot dynamics
(:mod:`wmr.robot`), the artificial potential field (:mod:`wmr.apf`), the
virtual-centre path (:mod:`wmr.path`), the virtual structure that turns it
into per-robot references (:mod:`wmr.virtual_structure`) and the formation
error (:mod:`wmr.formation`).  Nothing here imports fmpy or pythonfmu: the FMUs,
the controllers' prediction models and the tests all import these modules.
"""
