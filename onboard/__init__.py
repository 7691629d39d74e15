"""Onboard agent: RSSI in, SPSA connectivity-constrained coverage (Section IV), setpoints out."""
