"""Test FMU: a clock that refuses to step once ``current_time >= fail_time``."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status


class MtFail(Fmi2Slave):
    """Outputs the time at the end of each step; fails at ``fail_time``."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.fail_time = 1.0
        self.t = 0.0
        self.register_variable(Real("fail_time", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed))
        self.register_variable(Real("t", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        if current_time >= self.fail_time - 1e-9:
            self.log(f"mt_fail: refusing to step at t={current_time!r}", Fmi2Status.error)
            return False
        self.t = current_time + step_size
        return True
