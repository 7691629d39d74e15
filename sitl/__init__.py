"""Software-in-the-loop harness: simulated vehicles, the fast simulator, scenarios, reports."""
