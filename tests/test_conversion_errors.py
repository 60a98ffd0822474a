"""Bad input gets one clear error naming episode, file and reason; the other episodes are converted; an
interrupted conversion leaves no truncated dataset and ``--resume`` finishes it without duplicates."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from lerobot_egoavflow.conversion import dataset_writer
from lerobot_egoavflow.conversion.cli import main
from lerobot_egoavflow.conversion.convert import convert_episode
from lerobot_egoavflow.conversion.dataset_writer import convert_raw_dir
from lerobot_egoavflow.conversion.quality import REPORT_FILE
from lerobot_egoavflow.conversion.raw_format import BoardSpec, RawFormatError, read_raw_episode
from raw_template import N_FRAMES
from raw_template import copy_raw as _copy

from lerobot_egoavflow import features as feat


@pytest.fixture(scope="module")
def template(raw_template):
    torch.set_num_threads(1)
    return raw_template


def _corrupt_missing_file(ep: Path) -> None:
    (ep / "cotracker.npz").unlink()


def _corrupt_frame_count(ep: Path) -> None:
    (ep / "depth" / f"{N_FRAMES - 1:06d}.png").unlink()


def _corrupt_slam_nan(ep: Path) -> None:
    lines = (ep / "slam.txt").read_text().splitlines()
    lines[3] = "nan " + " ".join(lines[3].split()[1:])  # line 3 is frame 2 (after the header)
    (ep / "slam.txt").write_text("\n".join(lines) + "\n")


def _corrupt_tracks_inf(ep: Path) -> None:
    a = dict(np.load(ep / "cotracker.npz"))
    a["tracks"][4, 1, 0] = np.inf
    np.savez(ep / "cotracker.npz", **a)


def _corrupt_hand_nan(ep: Path) -> None:
    a = dict(np.load(ep / "hamer.npz"))
    t = int(np.flatnonzero(a["valid"])[1])
    a["keypoints_3d"][t, 3] = np.nan
    np.savez(ep / "hamer.npz", **a)


def _corrupt_no_board(ep: Path) -> None:
    for p in (ep / "rgb").glob("*.png"):
        img = cv2.imread(str(p))
        img[:] = cv2.GaussianBlur(img, (0, 0), 25)  # everything smeared: no marker survives
        cv2.imwrite(str(p), img)


def _corrupt_zero_depth(ep: Path) -> None:
    for p in (ep / "depth").glob("*.png"):
        cv2.imwrite(str(p), np.zeros_like(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))


def _corrupt_unreadable_image(ep: Path) -> None:
    (ep / "rgb" / "000003.png").write_bytes(b"this is not a png")


def _corrupt_truncated_image(ep: Path) -> None:
    p = ep / "depth" / "000005.png"
    p.write_bytes(p.read_bytes()[:200])  # a valid PNG header, the data cut off


def _corrupt_depth_8bit(ep: Path) -> None:
    p = ep / "depth" / "000002.png"
    cv2.imwrite(str(p), (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))


def _corrupt_image_size(ep: Path) -> None:
    p = ep / "rgb" / "000001.png"
    img = cv2.imread(str(p))
    cv2.imwrite(str(p), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))


def _corrupt_meta(ep: Path) -> None:
    meta = json.loads((ep / "meta.json").read_text())
    del meta["task"]
    (ep / "meta.json").write_text(json.dumps(meta))


CASES = {
    "missing_file": (_corrupt_missing_file, ["cotracker.npz | cotracker.pt", "missing file"]),
    "frame_count": (
        _corrupt_frame_count,
        ["depth/", f"has {N_FRAMES - 1} frames, the colour stream {N_FRAMES}"],
    ),
    "slam_nan": (_corrupt_slam_nan, ["slam.txt", "pose", "NaN or inf", "frame 2"]),
    "tracks_inf": (_corrupt_tracks_inf, ["cotracker.npz", "tracks", "NaN or inf", "frame 4"]),
    "hand_nan": (_corrupt_hand_nan, ["hamer.npz", "keypoints_3d", "NaN or inf"]),
    "no_board": (_corrupt_no_board, ["rgb", "board", f"not detected in any of the {N_FRAMES} frames"]),
    "zero_depth": (_corrupt_zero_depth, ["depth/", "all depth images are zero"]),
    "unreadable_image": (_corrupt_unreadable_image, ["rgb/000003.png", "unreadable image"]),
    "truncated_image": (_corrupt_truncated_image, ["depth/000005.png", "unreadable image"]),
    "depth_8bit": (_corrupt_depth_8bit, ["depth/000002.png", "single-channel uint16, got uint8"]),
    "image_size": (_corrupt_image_size, ["rgb/000001.png", "meta.json camera says"]),
    "meta": (_corrupt_meta, ["meta.json", "task", "missing key"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_episode_gets_one_clear_error(template, tmp_path, case):
    corrupt, expected = CASES[case]
    ep = tmp_path / "bad_episode"
    shutil.copytree(template / "episode_000", ep)
    corrupt(ep)
    with pytest.raises(RawFormatError) as info:
        convert_episode(ep, BoardSpec())
    message = str(info.value)
    assert "\n" not in message and message.startswith("episode 'bad_episode': ")
    for part in expected:
        assert part in message, (part, message)


@pytest.mark.slow
def test_cli_skips_bad_episodes_converts_the_rest_and_exits_nonzero(template, tmp_path, capsys):
    raw = _copy(template, tmp_path / "raw")
    shutil.copytree(template / "episode_001", raw / "episode_001b_bad")
    _corrupt_zero_depth(raw / "episode_001b_bad")
    shutil.copytree(template / "episode_002", raw / "episode_003_bad")
    _corrupt_missing_file(raw / "episode_003_bad")
    (raw / "episode_004_empty").mkdir()
    out = tmp_path / "out"
    args = ["--raw-dir", str(raw), "--repo-id", "test/cli", "--root", str(out), "--no-progress"]
    rc = main([*args, "--workers", "2", "--depth"])
    captured = capsys.readouterr()
    assert rc == 1
    errors = [line for line in (captured.out + captured.err).splitlines() if line.startswith("error: ")]
    assert len(errors) == 3
    assert any("episode 'episode_001b_bad': depth/" in e for e in errors)
    assert any("episode 'episode_003_bad': cotracker.npz" in e for e in errors)
    assert any("episode 'episode_004_empty': meta.json" in e for e in errors)

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("test/cli", root=out)
    assert ds.num_episodes == 3 and len(ds) == 3 * N_FRAMES
    assert tuple(ds.features[feat.DEPTH]["shape"]) == (240, 320, 1)
    frame = ds[N_FRAMES + 2]
    assert frame[feat.DEPTH].shape == (1, 240, 320) and frame[feat.IMAGE].shape == (3, 240, 320)
    raw_depth_mm = read_raw_episode(raw / "episode_001").depth[2].astype(np.float32)
    decoded_mm = frame[feat.DEPTH][0].numpy()  # LeRobot returns millimetres by default
    measured = raw_depth_mm > 0
    assert np.abs(decoded_mm - raw_depth_mm)[measured].mean() < 3.0  # 12-bit log quantisation
    assert (decoded_mm[~measured] == 0).all()  # "no measurement" survives
    report = json.loads((out / REPORT_FILE).read_text())
    assert [e["episode"] for e in report["episodes"]] == ["episode_000", "episode_001", "episode_002"]
    assert sorted(s["episode"] for s in report["skipped"]) == [
        "episode_001b_bad",
        "episode_003_bad",
        "episode_004_empty",
    ]

    # The worker processes wrote exactly what the pure per-episode conversion gives, in raw order.
    hf = ds.hf_dataset.with_format("numpy")
    for i, name in enumerate(["episode_000", "episode_001", "episode_002"]):
        ep = convert_episode(raw / name, BoardSpec())
        rows = np.asarray(hf["episode_index"]) == i
        np.testing.assert_array_equal(np.asarray(hf[feat.FLOW])[rows], ep.flow.astype(np.float32))
        np.testing.assert_array_equal(np.asarray(hf[feat.ACTION])[rows], ep.action.astype(np.float32))


@pytest.mark.slow  # two conversions through the CLI, one with a background worker (~4 s)
def test_one_worker_prefetch_keeps_errors_per_episode_and_writes_what_no_prefetch_writes(
    template, tmp_path, capsys
):
    raw = _copy(template, tmp_path / "raw", ["episode_000", "episode_002"])
    shutil.copytree(template / "episode_001", raw / "episode_001_bad")  # converted in the background
    _corrupt_unreadable_image(raw / "episode_001_bad")
    outputs = {}
    for flag in ([], ["--no-prefetch"]):
        out = tmp_path / f"out{len(flag)}"
        args = ["--raw-dir", str(raw), "--repo-id", "test/prefetch", "--root", str(out), "--no-progress"]
        assert main([*args, "--no-video", *flag]) == 1
        captured = capsys.readouterr()
        errors = [line for line in (captured.out + captured.err).splitlines() if line.startswith("error: ")]
        assert errors == ["error: episode 'episode_001_bad': rgb/000003.png: -: unreadable image"]
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        hf = LeRobotDataset("test/prefetch", root=out).hf_dataset.with_format("numpy")
        outputs[len(flag)] = {
            k: np.asarray(hf[k]) for k in (feat.STATE, feat.FLOW, feat.ACTION, "episode_index")
        }
    assert len(outputs[0]["episode_index"]) == 2 * N_FRAMES
    for key, value in outputs[0].items():
        np.testing.assert_array_equal(value, outputs[1][key])


def test_output_exists_or_interrupted_run_needs_resume(template, tmp_path, capsys):
    raw = _copy(template, tmp_path / "raw", ["episode_000"])
    out = tmp_path / "out"
    args = ["--raw-dir", str(raw), "--repo-id", "test/x", "--root", str(out), "--no-progress", "--no-video"]
    assert main(args) == 0
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert main([*args[:-1], "--raw-dir", str(tmp_path / "nope")]) == 2


@pytest.mark.slow  # four conversions with video and two dataset loads (~7 s)
def test_interrupted_conversion_leaves_no_dataset_and_resume_finishes_it(template, tmp_path, monkeypatch):
    raw = _copy(template, tmp_path / "raw")
    out = tmp_path / "out"
    real_write = dataset_writer.write_episode_dataset
    calls = []
    crash = [True]

    def crash_in_second_episode(episode, repo_id, root, spec, writer, on_frame=None):
        calls.append(episode.name)
        if crash[0] and len(calls) == 2:  # killed half-way through writing the second episode's frames
            crash[0] = False

            def on_frame_then_die(count=[0]):  # noqa: B006
                count[0] += 1
                if count[0] == N_FRAMES // 2:
                    raise KeyboardInterrupt

            return real_write(episode, repo_id, root, spec, writer, on_frame_then_die)
        return real_write(episode, repo_id, root, spec, writer, on_frame)

    monkeypatch.setattr(dataset_writer, "write_episode_dataset", crash_in_second_episode)
    kwargs = {"video": True, "progress": False, "log": lambda m: None}
    with pytest.raises(KeyboardInterrupt):
        convert_raw_dir(raw, "test/resume", out, **kwargs)
    assert not out.exists()  # nothing that loads but is truncated
    staging = dataset_writer._staging_dir(out)
    assert sorted(p.name for p in (staging / "episodes").iterdir()) == ["episode_000"]
    with pytest.raises(dataset_writer.ConversionError, match="--resume"):
        convert_raw_dir(raw, "test/resume", out, **kwargs)

    calls.clear()
    report = convert_raw_dir(raw, "test/resume", out, resume=True, **kwargs)
    assert calls == ["episode_001", "episode_002"] and report.ok
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("test/resume", root=out)
    assert ds.num_episodes == 3 and len(ds) == 3 * N_FRAMES
    assert not staging.exists()

    # New raw episodes are appended by --resume, the converted ones are not touched.
    shutil.copytree(template / "episode_000", raw / "episode_003")
    calls.clear()
    report = convert_raw_dir(raw, "test/resume", out, resume=True, **kwargs)
    assert calls == ["episode_003"]
    ds = LeRobotDataset("test/resume", root=out)
    assert ds.num_episodes == 4 and len(ds) == 4 * N_FRAMES
    assert [e.episode for e in report.episodes] == [
        "episode_000",
        "episode_001",
        "episode_002",
        "episode_003",
    ]
    hf = ds.hf_dataset.with_format("numpy")
    state = np.asarray(hf[feat.STATE])
    ep_index = np.asarray(hf["episode_index"])
    np.testing.assert_array_equal(state[ep_index == 3], state[ep_index == 0])  # the same raw episode
    np.testing.assert_array_equal(np.asarray(hf["index"]), np.arange(4 * N_FRAMES))

    # A resume with other options than the dataset was made with is refused.
    with pytest.raises(dataset_writer.ConversionError, match="other options"):
        convert_raw_dir(raw, "test/resume", out, resume=True, depth=True, progress=False, log=lambda m: None)
