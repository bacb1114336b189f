"""Controller algorithms (pure NumPy/SciPy), one module each, and the one
controller interface that every controller FMU shares (:mod:`controllers.interface`)."""
