"""egoavflow-record --from-file: a RealSense recording written with pyrealsense2's ``software_device`` and
``recorder`` (colour rgb8 + z16 depth of a synthetic recording with known ground truth, no camera
needed), played back into a raw episode that converts like the canonical episode of the same frames."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from lerobot_egoavflow.conversion.convert import ConversionOptions, convert_episode
from lerobot_egoavflow.conversion.raw_format import RawEpisode, write_raw_episode
from lerobot_egoavflow.conversion.realsense_record import main as record_main

from lerobot_egoavflow.board import BoardSpec
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.sim.synthetic_recording import SyntheticConfig, make_synthetic_episode

rs = pytest.importorskip("pyrealsense2")
N_FRAMES = 24


def write_realsense_recording(episode: RawEpisode, path: Path) -> None:
    """A ``.db3`` as ``rs.recorder`` writes it from a device: a software device with a depth sensor (z16,
    depth units 0.001) and a colour sensor (rgb8) sharing the colour intrinsics, identity extrinsics
    (depth already aligned, so ``rs.align`` keeps it), one frame pair per synthetic frame at 30 fps."""
    cam = episode.camera
    dev = rs.software_device()
    depth_sensor, colour_sensor = dev.add_sensor("Stereo Module"), dev.add_sensor("RGB Camera")
    intr = rs.intrinsics()
    intr.width, intr.height = cam.width, cam.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = cam.fx, cam.fy, cam.cx, cam.cy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    profiles = []
    for sensor, stream, fmt, bpp, uid in (
        (depth_sensor, rs.stream.depth, rs.format.z16, 2, 0),
        (colour_sensor, rs.stream.color, rs.format.rgb8, 3, 1),
    ):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = stream, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt, vs.intrinsics = cam.width, cam.height, 30, bpp, fmt, intr
        profiles.append(sensor.add_video_stream(vs).as_video_stream_profile())
    depth_sensor.add_read_only_option(rs.option.depth_units, episode.depth_scale)
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], identity)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(4 * N_FRAMES)
    for sensor, prof in zip((depth_sensor, colour_sensor), profiles, strict=True):
        sensor.open(prof)
        sensor.start(queue)
    for t in range(episode.num_frames):
        for sensor, prof, data, bpp in (
            (depth_sensor, profiles[0], episode.depth[t], 2),
            (colour_sensor, profiles[1], episode.rgb[t], 3),
        ):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = np.ascontiguousarray(data), bpp, cam.width * bpp
            f.timestamp, f.frame_number = 1000.0 * t / 30.0, t
            f.domain, f.profile = rs.timestamp_domain.hardware_clock, prof
            sensor.on_video_frame(f)
        time.sleep(0.01)
    for sensor in (depth_sensor, colour_sensor):
        sensor.stop()
        sensor.close()
    del recorder  # the file is complete once the recorder is released


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    episode, _ = make_synthetic_episode(N_FRAMES, seed=8, config=SyntheticConfig(width=320), name="ep")
    root = tmp_path_factory.mktemp("record")
    write_realsense_recording(episode, root / "recording.db3")
    out = root / "raw" / "ep"
    assert (
        record_main(
            [
                "--from-file",
                str(root / "recording.db3"),
                "--out",
                str(out),
                "--task",
                episode.task,
                "--no-progress",
            ]
        )
        == 0
    )
    return episode, root, out


def test_recorded_frames_intrinsics_depth_scale_and_timestamps(recorded):
    episode, _, out = recorded
    meta = json.loads((out / "meta.json").read_text())
    cam = PinholeCamera.from_dict(meta["camera"])
    assert (cam.width, cam.height) == (episode.camera.width, episode.camera.height)
    np.testing.assert_allclose(
        [cam.fx, cam.fy, cam.cx, cam.cy],
        [episode.camera.fx, episode.camera.fy, episode.camera.cx, episode.camera.cy],
        rtol=1e-6,
    )
    assert meta["depth_scale"] == pytest.approx(0.001)
    numbers = np.asarray(meta["frame_numbers"])
    assert len(numbers) >= N_FRAMES - 1 and np.all(np.diff(numbers) == 1)  # played back in order
    np.testing.assert_allclose(meta["frame_timestamps_s"], numbers / 30.0, atol=1e-4)
    import cv2

    for i, n in enumerate(numbers[:3]):
        rgb = cv2.imread(str(out / "rgb" / f"{i:06d}.png"))[..., ::-1]
        np.testing.assert_array_equal(rgb, episode.rgb[n])
        depth = cv2.imread(str(out / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        both = (depth > 0) & (episode.depth[n] > 0)
        # rs.align re-projects every depth pixel: a few land one pixel over, next to dropouts some are lost.
        assert (depth[both] == episode.depth[n][both]).mean() > 0.95
        assert both.sum() > 0.9 * (episode.depth[n] > 0).sum()


def test_recorded_episode_converts_like_the_canonical_one(recorded):
    """The tools' outputs for the recorded frames added, the episode converts; against the canonical
    episode of the same frames the camera poses agree within 2 mm and the gripper within 5 mm."""
    episode, root, out = recorded
    numbers = np.asarray(json.loads((out / "meta.json").read_text())["frame_numbers"])
    canonical = root / "canonical" / "ep"
    write_raw_episode(canonical, episode)
    for f in ("hamer.npz", "cotracker.npz"):
        with np.load(canonical / f) as z:
            np.savez(out / f, **{k: z[k][numbers] for k in z.files})
    np.savetxt(out / "slam.txt", np.loadtxt(canonical / "slam.txt")[numbers], fmt="%.9f")
    opts = ConversionOptions(threads=1, keep_rgb=False)
    got = convert_episode(out, BoardSpec(), opts)
    ref = convert_episode(canonical, BoardSpec(), opts)
    cam = np.linalg.norm(got.T_marker_cam[:, :3, 3] - ref.T_marker_cam[numbers, :3, 3], axis=1)
    grip = np.linalg.norm(got.state[:, :3] - ref.state[numbers, :3], axis=1)
    assert cam.max() < 0.002 and grip.max() < 0.005, (cam.max(), grip.max())


@pytest.mark.slow  # a recorder subprocess played at the recorded pace
def test_ctrl_c_leaves_a_complete_episode(recorded, tmp_path):
    """SIGINT while recording (played at the recorded pace): every written frame has colour and depth,
    and meta.json lists exactly those frames."""
    import signal
    import subprocess
    import sys

    _, root, _ = recorded
    out = tmp_path / "ep"
    cmd = [sys.executable, "-m", "lerobot_egoavflow.conversion.realsense_record", "--from-file"]
    cmd += [str(root / "recording.db3"), "--out", str(out), "--task", "t", "--real-time", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "rgb" / "000003.png").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert "stopped by Ctrl-C" in stdout
    meta = json.loads((out / "meta.json").read_text())
    n = len(meta["frame_timestamps_s"])
    assert 4 <= n < N_FRAMES
    assert sorted(p.name for p in (out / "rgb").iterdir()) == [f"{i:06d}.png" for i in range(n)]
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"{i:06d}.png" for i in range(n)]


def test_existing_episode_is_not_overwritten(recorded, capsys):
    _, root, out = recorded
    assert record_main(["--from-file", str(root / "recording.db3"), "--out", str(out), "--task", "t"]) == 2
    assert "already holds an episode" in capsys.readouterr().err
