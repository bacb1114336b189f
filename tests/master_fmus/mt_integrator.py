"""Test FMU: forward-Euler integrator ``y[k+1] = y[k] + h * u[k]``."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class MtIntegrator(Fmi2Slave):
    """Discrete integrator of its input over each communication step."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.y0 = 0.0
        self.u = 0.0
        self.y = 0.0
        self.register_variable(Real("y0", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed))
        self.register_variable(Real("u", causality=Fmi2Causality.input))
        self.register_variable(Real("y", causality=Fmi2Causality.output))

    def exit_initialization_mode(self):
        self.y = self.y0

    def do_step(self, current_time, step_size):
        self.y += step_size * self.u
        return True
