"""Settings for the whole suite.

Hypothesis: no per-example deadline and no "too slow" health check, in every
property test, including those that set their own ``settings`` (they start from
this profile). Both measure wall-clock time, which on a loaded machine says
more about the machine than about the code (the first example also pays
numba's compile or cache load), so they would fail at random there.
"""

from __future__ import annotations

try:
    from hypothesis import HealthCheck, settings
except ImportError:  # not installed: there are no property tests to set
    pass
else:
    settings.register_profile(
        "replaybuf", deadline=None, suppress_health_check=[HealthCheck.too_slow]
    )
    settings.load_profile("replaybuf")
