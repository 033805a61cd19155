"""A deterministic clock for RateLoop's tests: no wall clock, so timing logic is tested exactly."""


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        self.t += 1e-7  # every clock read costs a little, so spins terminate
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s
