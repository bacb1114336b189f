"""Test FMU: Integer and Boolean ports.

Each step ``count`` grows by one and ``odd`` tells whether it is odd; ``echo``
is ``n_in + 0.5 * b_in`` of the inputs the step was taken on.
"""

from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real


class MtDiscrete(Fmi2Slave):
    """Counter with Integer/Boolean outputs and an echo of its Integer/Boolean inputs."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.n_in = 0
        self.b_in = False
        self.count = 0
        self.odd = False
        self.echo = 0.0
        self.register_variable(Integer("n_in", causality=Fmi2Causality.input,
                                       variability=Fmi2Variability.discrete))
        self.register_variable(Boolean("b_in", causality=Fmi2Causality.input,
                                       variability=Fmi2Variability.discrete))
        self.register_variable(Integer("count", causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete))
        self.register_variable(Boolean("odd", causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete))
        self.register_variable(Real("echo", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        self.echo = self.n_in + 0.5 * self.b_in
        self.count += 1
        self.odd = self.count % 2 == 1
        return True
