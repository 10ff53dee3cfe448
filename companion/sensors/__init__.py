"""The sensor intake: camera, ToF depth and recordings in; time-matched, posed keyframes out.

Sources deliver frames (frames, sources), the vehicle's poses and clock come from its telemetry
(pose_history, timesync), and the intake pairs them into keyframes for the mapping worker (intake).
settings declares the config section sensors. May import: mapping (cameras, keyframe selection),
companion.link (the depth stream's address and its config field), companion.service.
"""
