"""`safer-splat identify`: the vehicle's actuation model and error sizes from a flight log, as a config block.

flight_log reads a daemon tlog or a PX4 ULog; fit fits the model of filter.actuation and measures the tracking
and (with the truth) the estimate's errors; report prints the block and how well the model explains the flight.
"""
