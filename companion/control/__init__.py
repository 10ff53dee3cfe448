"""The control path: vehicle state, ground-station verdicts, the demand, the filter's command, the safety state.

A ground-station frame gets a verdict (gcs_policy; a refused one gets the answer its protocol expects,
refusals), a taken setpoint becomes a demand (setpoints, global_frame), the core filters the demand against
the map on the state the command will meet (core, state_intake, speed_governor, unseen_space), and the safety
state machine says what the vehicle gets (safety_state; telemetry reports it). Pure logic with an injected
clock: no sockets, no tasks. settings declares the config sections control, policy and unseen_space.
May import: filter, mapping (its free-space record), companion.service.
"""
