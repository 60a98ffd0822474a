"""The converter never produces silently wrong data and never leaves processes behind.

One test per class: damaged image and video files fail with one line; implausible hands, tracks and
SLAM scales fail with the value and the likely cause; the dataset's shape is the majority of all
episodes; ``--workers`` processes end with the converter (SIGKILL included), SIGINT/SIGTERM stop
cleanly, a lock keeps a second conversion out, and ``--resume`` after a kill gives the same dataset.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot_egoavflow.conversion.cli import main
from lerobot_egoavflow.conversion.dataset_writer import _staging_dir, convert_raw_dir
from raw_template import copy_raw as _copy


@pytest.fixture(scope="module")
def template(raw_template):
    torch.set_num_threads(1)
    return raw_template


def _cli_args(raw: Path, out: Path, *extra: str) -> list[str]:
    return ["--raw-dir", str(raw), "--repo-id", "test/rel", "--root", str(out), "--no-progress", *extra]


def _error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error: ")]


# ---------------------------------------------------------------------------------------------- processes


def _processes_with(marker: str) -> list[int]:
    """Pids of the live processes whose environment holds ``marker`` (the conversion's and its children)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if marker.encode() in (d / "environ").read_bytes():
                stat = (d / "stat").read_text()
                if stat.rsplit(")", 1)[1].split()[0] != "Z":  # zombies are already dead
                    pids.append(int(d.name))
        except OSError:
            continue
    return pids


def _start_cli(args: list[str], marker: str) -> subprocess.Popen:
    env = {**os.environ, "EGOAVFLOW_TEST_MARKER": marker, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "lerobot_egoavflow.conversion.cli", *args]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_a_shard_being_written(staging: Path, proc: subprocess.Popen, timeout_s: float = 240) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the conversion ended before it could be interrupted: {proc.communicate()}")
        if any((staging / "episodes").glob(".tmp-*")):
            return
        time.sleep(0.02)
    raise AssertionError("no shard was started in time")


def _wait_until_gone(marker: str, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (alive := _processes_with(marker)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return alive


def _tree(path: Path) -> dict[str, int]:
    return {str(p.relative_to(path)): p.stat().st_size for p in path.rglob("*") if p.is_file()}


def _dataset_digest(root: Path) -> dict[str, str]:
    """sha256 of every data column and of every decoded video frame of the dataset at ``root``."""
    import av
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hf = LeRobotDataset("test/rel", root=root).hf_dataset.with_format("numpy")
    digest = {
        k: hashlib.sha256(np.ascontiguousarray(np.asarray(hf[k])).tobytes()).hexdigest() for k in hf.features
    }
    for video in sorted((root / "videos").rglob("*.mp4")):
        h = hashlib.sha256()
        with av.open(str(video)) as container:
            for frame in container.decode(video=0):
                h.update(frame.to_ndarray(format="rgb24").tobytes())
        digest[str(video.relative_to(root))] = h.hexdigest()
    return digest


@pytest.mark.slow
def test_sigkill_of_the_converter_ends_its_workers_and_resume_gives_the_same_dataset(template, tmp_path):
    raw = _copy(template, tmp_path / "raw", ["episode_000", "episode_001", "episode_002", "episode_003"])
    out = tmp_path / "out"
    marker = uuid.uuid4().hex
    args = _cli_args(raw, out, "--workers", "2", "--encoder-threads", "1")
    proc = _start_cli(args, marker)
    _wait_for_a_shard_being_written(_staging_dir(out), proc)
    assert len(_processes_with(marker)) >= 3  # the converter, the fork server and the workers
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    alive = _wait_until_gone(marker, timeout_s=5.0)
    assert not alive, f"processes of the killed conversion still alive: {alive}"
    staging = _staging_dir(out)
    before = _tree(staging)
    time.sleep(1.0)
    assert _tree(staging) == before  # nothing writes into the staging folder any more
    assert not out.exists()

    resumed = subprocess.run(
        [sys.executable, "-m", "lerobot_egoavflow.conversion.cli", *args, "--resume"],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert resumed.returncode == 0, resumed.stderr
    reference = tmp_path / "reference"
    assert main(_cli_args(raw, reference, "--encoder-threads", "1")) == 0
    assert _dataset_digest(out) == _dataset_digest(reference)


# ---------------------------------------------------------------------------------------------- 1. decoding


def _truncate_png(ep: Path) -> str:
    p = ep / "rgb" / "000002.png"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])  # OpenCV decodes the top half of it
    return "rgb/000002.png"


def _flip_png_bits(ep: Path) -> str:
    p = ep / "depth" / "000003.png"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x10  # one bit inside the compressed image data: its chunk CRC fails
    p.write_bytes(bytes(data))
    return "depth/000003.png"


def _truncate_jpeg(ep: Path) -> str:
    import cv2

    png = ep / "rgb" / "000001.png"
    jpg = png.with_suffix(".jpg")
    cv2.imwrite(str(jpg), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 95])
    png.unlink()
    jpg.write_bytes(jpg.read_bytes()[: jpg.stat().st_size * 2 // 3])
    return "rgb/000001.jpg"


def _corrupt_mp4_frame(ep: Path) -> str:
    """Damage one frame of ``rgb.mp4`` (16 bytes in the middle of its packet); the file still parses."""
    import av
    from lerobot_egoavflow.conversion.raw_format import read_raw_episode, write_raw_episode

    raw = read_raw_episode(ep)
    shutil.rmtree(ep / "rgb")
    write_raw_episode(ep, raw, rgb_format="mp4")
    path = ep / "rgb.mp4"
    with av.open(str(path)) as container:
        packets = [(p.pos, p.size) for p in container.demux(video=0) if p.size]
    pos, size = packets[3]
    data = bytearray(path.read_bytes())
    for i in range(pos + size // 2, pos + size // 2 + 16):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    return "rgb.mp4"


DAMAGE = {
    "truncated_png": (_truncate_png, "corrupt or truncated image"),
    "bit_flipped_png": (_flip_png_bits, "corrupt or truncated image"),
    "truncated_jpeg": (_truncate_jpeg, "corrupt or truncated image"),
    # FFmpeg reports the damage as a decoder error or as a frame flagged corrupt, by timing.
    "corrupt_mp4_frame": (_corrupt_mp4_frame, "corrupt"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_damaged_image_or_video_fails_with_one_line(template, tmp_path, case):
    from lerobot_egoavflow.conversion.convert import convert_episode
    from lerobot_egoavflow.conversion.raw_format import BoardSpec, RawFormatError

    damage, reason = DAMAGE[case]
    ep = tmp_path / "ep"
    shutil.copytree(template / "episode_000", ep)
    file = damage(ep)
    with pytest.raises(RawFormatError) as info:
        convert_episode(ep, BoardSpec())
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"episode 'ep': {file}: -: "), message
    assert reason in message, message


# ------------------------------------------------------------------------------------------ 2. plausibility


def _rewrite_npz(path: Path, **changes) -> None:
    arrays = dict(np.load(path))
    for key, fn in changes.items():
        arrays[key] = fn(arrays[key])
    np.savez(path, **arrays)


def _hand_in_millimetres(ep: Path) -> None:
    _rewrite_npz(ep / "hamer.npz", keypoints_3d=lambda kp: kp * 1000.0)


def _hand_from_another_camera(ep: Path) -> None:
    def behind(kp):  # the same pixels, 2.5x as far: the depth image sees the hand much nearer
        return kp * 2.5

    _rewrite_npz(ep / "hamer.npz", keypoints_3d=behind)


def _tracks_at_256(ep: Path) -> None:
    _rewrite_npz(ep / "cotracker.npz", tracks=lambda uv: uv * np.array([256 / 320, 256 / 240], np.float32))


def _tracks_at_twice_the_size(ep: Path) -> None:
    _rewrite_npz(ep / "cotracker.npz", tracks=lambda uv: uv * 2.0)


def _slam_in_other_units(ep: Path) -> None:
    lines = (ep / "slam.txt").read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        v = [float(x) for x in line.split()]
        out.append(" ".join(f"{x:.9f}" for x in [*(np.array(v[:3]) * 0.25), *v[3:]]))
    (ep / "slam.txt").write_text("\n".join(out) + "\n")


IMPLAUSIBLE = {
    "hand_millimetres": (_hand_in_millimetres, ["hamer", "keypoints_3d", "hand size", "millimetres (x1000)"]),
    "hand_other_camera": (
        _hand_from_another_camera,
        ["hamer", "keypoints_3d", "depth image reads", "camera"],
    ),
    "tracks_256": (_tracks_at_256, ["cotracker", "tracks", "computed at 256x256", "320x240"]),
    "tracks_outside": (_tracks_at_twice_the_size, ["cotracker", "tracks", "outside", "probably 640x480"]),
    "slam_scale": (_slam_in_other_units, ["slam", "scale", "not metric", "--slam-scale estimate"]),
}


@pytest.mark.parametrize("case", sorted(IMPLAUSIBLE))
def test_implausible_input_fails_naming_the_value_and_the_cause(template, tmp_path, case):
    from lerobot_egoavflow.conversion.convert import ConversionOptions, convert_episode
    from lerobot_egoavflow.conversion.marker_frame import AlignmentConfig
    from lerobot_egoavflow.conversion.quality import PlausibilityConfig
    from lerobot_egoavflow.conversion.raw_format import BoardSpec, RawFormatError

    damage, expected = IMPLAUSIBLE[case]
    ep = tmp_path / "ep"
    shutil.copytree(template / "episode_001", ep)
    options = ConversionOptions(alignment=AlignmentConfig(scale="metric"))
    convert_episode(ep, BoardSpec(), options)  # the intact episode passes every check
    damage(ep)
    with pytest.raises(RawFormatError) as info:
        convert_episode(ep, BoardSpec(), options)
    message = str(info.value)
    assert "\n" not in message and message.startswith("episode 'ep': "), message
    for part in expected:
        assert part in message, (part, message)
    # Each limit is an option: disabled, the same input converts.
    convert_episode(
        ep,
        BoardSpec(),
        ConversionOptions(alignment=options.alignment, plausibility=PlausibilityConfig(enabled=False)),
    )


# ---------------------------------------------------------------------------------------------- 3. shape


def test_dataset_shape_is_the_majority_and_the_outliers_are_named(template, tmp_path):
    raw = _copy(template, tmp_path / "raw", ["episode_000", "episode_001", "episode_002", "episode_003"])
    # The outliers sort first: fewer query points in episode_000, another frame rate in episode_001.
    _rewrite_npz(
        raw / "episode_000" / "cotracker.npz", tracks=lambda a: a[:, :4], visibility=lambda a: a[:, :4]
    )
    meta = raw / "episode_001" / "meta.json"
    meta.write_text(meta.read_text().replace('"fps": 30.0', '"fps": 15.0'))
    lines: list[str] = []
    report = convert_raw_dir(raw, "test/rel", tmp_path / "out", video=False, progress=False, log=lines.append)
    assert [q.episode for q in report.episodes] == ["episode_002", "episode_003"]
    assert sorted(report.failures) == ["episode_000", "episode_001"]
    assert (
        "4 query points, the dataset has 6 (3 of 4 episodes; --n-points sets it)"
        in report.failures["episode_000"]
    )
    assert "fps: 15, the dataset has 30 (3 of 4 episodes; --fps sets it)" in report.failures["episode_001"]
    assert len(lines) == 2 and all("episode_002" not in x and "episode_003" not in x for x in lines)

    # An explicit shape keeps the episodes that have it.
    report = convert_raw_dir(
        raw, "test/rel", tmp_path / "out4", video=False, progress=False, log=lines.append, n_points=4
    )
    assert [q.episode for q in report.episodes] == ["episode_000"]


# ---------------------------------------------------------------------------------------------- 4. processes


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT"])
def test_sigterm_and_ctrl_c_stop_cleanly_with_one_line(template, tmp_path, how):
    raw = _copy(template, tmp_path / "raw", ["episode_000", "episode_001", "episode_002", "episode_003"])
    out = tmp_path / "out"
    marker = uuid.uuid4().hex
    env = {**os.environ, "EGOAVFLOW_TEST_MARKER": marker, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "lerobot_egoavflow.conversion.cli", *_cli_args(raw, out, "--workers", "2")]
    # A session of its own: Ctrl-C in a terminal signals the whole foreground process group.
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    _wait_for_a_shard_being_written(_staging_dir(out), proc)
    if how == "SIGTERM":
        os.kill(proc.pid, signal.SIGTERM)
    else:
        os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == (143 if how == "SIGTERM" else 130)
    assert "Traceback" not in stdout + stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"interrupted by {how}: "), stderr
    assert "episodes are converted and kept in" in lines[0] and "--resume" in lines[0]
    assert not _wait_until_gone(marker, timeout_s=5.0)
    assert not list((_staging_dir(out) / "episodes").glob(".tmp-*"))  # no half-written shard is left
    assert not out.exists()


def test_a_second_conversion_of_the_same_root_is_refused(template, tmp_path, capsys):
    from filelock import FileLock

    raw = _copy(template, tmp_path / "raw", ["episode_000"])
    out = tmp_path / "out"
    with FileLock(tmp_path / ".out.lock"):  # what a running conversion holds
        assert main(_cli_args(raw, out, "--no-video")) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        f"error: another egoavflow-convert is writing {out} (it holds {tmp_path / '.out.lock'}); wait for it "
        "to finish, or choose another --root"
    ]
    assert not out.exists() and not _staging_dir(out).exists()


def test_root_that_is_a_file_gets_one_clear_error(template, tmp_path, capsys):
    raw = _copy(template, tmp_path / "raw", ["episode_000"])
    out = tmp_path / "out"
    out.write_text("my notes")
    assert main(_cli_args(raw, out, "--no-video")) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "error: --root is a file, not a folder: choose a folder for the dataset"
    ]
    assert out.read_text() == "my notes"


def test_broken_episode_link_is_reported_and_every_error_printed_once(template, tmp_path, capsys):
    raw = _copy(template, tmp_path / "raw", ["episode_000", "episode_002"])
    target = tmp_path / "unmounted_disk" / "episode_001"
    (raw / "episode_001").symlink_to(target)
    shutil.copytree(template / "episode_003", raw / "episode_003")
    (raw / "episode_003" / "slam.txt").unlink()
    assert main(_cli_args(raw, tmp_path / "out", "--no-video")) == 1
    captured = capsys.readouterr()
    text = captured.out + captured.err
    errors = _error_lines(text)
    assert errors == [
        f"error: episode 'episode_001': episode_001: -: broken symbolic link (to {target})",
        "error: episode 'episode_003': slam.txt | slam.npy: -: missing file",
    ]
    for e in errors:
        assert text.count(e[len("error: ") :]) == 1, text  # printed once, not again in the summary
    assert "skipped 2 episodes (errors above): episode_001, episode_003" in text
