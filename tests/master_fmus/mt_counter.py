"""Test FMU: discrete counter, ``y[k+1] = y[k] + increment``."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class MtCounter(Fmi2Slave):
    """Counter whose output grows by ``increment`` every communication step."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.increment = 1.0
        self.y = 0.0
        self.register_variable(Real("increment", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed))
        self.register_variable(Real("y", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        self.y += self.increment
        return True
