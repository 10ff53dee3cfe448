"""A TUM-layout recording of a simulated survey, replayed through the daemon's sensor path (TumReplaySource ->
SensorIntake -> keyframe selection), maps the room as well as the same survey mapped live."""

import asyncio

import numpy as np
import pytest

from companion.sensors.intake import IntakeConfig, SensorIntake
from companion.sensors.sources import TumReplaySource
from mapping.keyframes import KeyframeConfig
from sitl_tests.flights import fly_survey, map_keyframes, room_survey, survey_rig
from sitl_tests.map_quality import evaluate, observed_samples
from sitl_tests.scenes import load_scene
from sitl_tests.sensors import record_flight

pytestmark = pytest.mark.timeout(300)


def test_replayed_recording_maps_the_room_as_well_as_live(tmp_path):
    scene = load_scene("room")
    survey = room_survey(rate_hz=2.0).subset(slice(0, 48))  # the first lap
    live_rig = survey_rig(scene, noise_std_m=0.01, seed=5)
    live = fly_survey(live_rig, survey, KeyframeConfig())
    rec_rig = survey_rig(scene, noise_std_m=0.01, seed=6)  # another noise draw, as a second flight would have
    record_flight(rec_rig, tmp_path / "rec", survey.times_s, survey.positions_ned, survey.quats_wxyz)

    source = TumReplaySource(tmp_path / "rec", rate=0.0)
    intake = SensorIntake(source.rgb_mount, source.depth_mount, source.pose_history(), None,
                          IntakeConfig(keyframes=KeyframeConfig()))

    async def collect():
        return [kf async for kf in intake.keyframes([source])]

    replayed = asyncio.run(asyncio.wait_for(collect(), 240))
    assert abs(len(replayed) - len(live)) <= 2  # the same selector on the same poses
    samples = observed_samples(scene, live_rig.tof, [k.p_ned for k in live], [k.q_body_to_ned_wxyz for k in live])
    q_live = evaluate(scene, map_keyframes(live)[0], samples)
    q_replay = evaluate(scene, map_keyframes(replayed)[0], samples)
    print(f"live: {q_live}\nreplay: {q_replay}")
    assert q_replay.completeness >= 0.99 and q_replay.floaters <= 0.01
    assert abs(q_replay.completeness - q_live.completeness) <= 0.005
    assert abs(q_replay.n_gaussians - q_live.n_gaussians) <= 0.1 * q_live.n_gaussians
    # and the replayed keyframes carry the recorded poses (16-bit depth at 1/5000 m aside)
    np.testing.assert_allclose(replayed[0].p_ned, survey.positions_ned[0], atol=1e-6)
