"""Channel truth and SiK radio emulation for the mavswarm simulator.

Sans-IO and seeded: every object here is driven by time, positions and transmit powers and
returns samples or bytes; nothing opens a socket or reads a clock. Field code never imports
this package.
"""
