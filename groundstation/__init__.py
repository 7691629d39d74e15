"""Ground-station service: power, routing and projected waypoints (Section V)."""
