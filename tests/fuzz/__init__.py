"""Hostile-input fuzzing of the agent, the ground station and the simulated vehicle: the
seeded rigs that ``tests/test_fuzz.py`` and ``bench/fuzz.py`` run (see :mod:`tests.fuzz.common`)."""
