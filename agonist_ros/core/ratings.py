"""The muscles' rating, the one pressure limit every layer derives its bound from (no rclpy)."""

#: Rated pressure of the low-pressure McKibben muscles (paper Table 1), MPa gauge.
#: ``HandModel`` refuses a ``p_max`` above it, the valve driver bounds its ``p_max`` by it,
#: the simulated muscles are characterised at it (Table 3) and the raw CAN layout's full
#: scale defaults to it.
RATED_PRESSURE = 0.2
