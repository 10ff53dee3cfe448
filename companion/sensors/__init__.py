"""The sensor intake: camera, ToF depth and recordings in; time-matched, posed keyframes out.

Sources deliver frames (frames, sources), the vehicle's poses and clock come from its telemetry
(pose_history, timesync), and the intake pairs them into keyframes for the mapping worker (intake).
May import: mapping (cameras, keyframe selection), companion.service.
"""
