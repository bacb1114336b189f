"""Test FMU: raises from ``do_step`` at ``fail_time`` (pythonfmu reports fmi2Fatal)."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class MtRaise(Fmi2Slave):
    """Clock whose ``do_step`` raises an exception once ``current_time >= fail_time``."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.fail_time = 1.0
        self.t = 0.0
        self.register_variable(Real("fail_time", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed))
        self.register_variable(Real("t", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        if current_time >= self.fail_time - 1e-9:
            raise RuntimeError(f"mt_raise: exploded at t={current_time!r}")
        self.t = current_time + step_size
        return True
