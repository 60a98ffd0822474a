"""egoavflow-import: each tool's outputs, written the way the tool writes them from one synthetic
recording with known ground truth, imported and converted; the result must agree with the canonical
raw episode of the same recording (gripper 5 mm, camera 2 mm / 0.2 deg, flow 2 mm, gripper state and
flow indicator exact). Each fixture writer names the public function or file of the tool it follows.
"""

from __future__ import annotations

import csv
import json
import pickle
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from lerobot_egoavflow.conversion.convert import ConversionOptions, convert_episode
from lerobot_egoavflow.conversion.importers import ImportOptions, detect, import_episode
from lerobot_egoavflow.conversion.importers import cli as import_cli
from lerobot_egoavflow.conversion.importers.hands import cam_crop_to_full, network_focal_length
from lerobot_egoavflow.conversion.importers.trajectory import T_ARKIT_OPENCV
from lerobot_egoavflow.conversion.raw_format import RawEpisode, write_raw_episode

from lerobot_egoavflow import features as feat
from lerobot_egoavflow.board import BoardSpec
from lerobot_egoavflow.errors import RawFormatError
from lerobot_egoavflow.geometry.camera import PinholeCamera
from lerobot_egoavflow.geometry.se3 import invert_transform, matrix_to_quat_xyzw, rotation_angle
from lerobot_egoavflow.sim.synthetic_recording import SyntheticConfig, make_synthetic_episode

N_FRAMES = 61  # DROID's stride 3 then ends on the last frame
WIDTH = 320
FPS = 30.0
T0 = 1700000000.0  # the recorder's clock at frame 0 (seconds)
LEFT = np.arange(N_FRAMES) % 4 == 1  # a quarter of the detections are left hands


# ---------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[RawEpisode, Path]:
    torch.set_num_threads(1)
    # Two seconds at 30 fps from the approach to the grasp: a real recording's motion per frame.
    cfg = SyntheticConfig(width=WIDTH, timeline=(0.1, 0.5))
    episode, _ = make_synthetic_episode(N_FRAMES, seed=5, config=cfg, name="ep")
    episode.is_right = ~LEFT  # the converter ignores the side; the importers must keep mirroring right
    root = tmp_path_factory.mktemp("importers")
    write_raw_episode(root / "canonical" / "ep", episode)
    return episode, root


def _convert(episode_dir: Path):
    return convert_episode(episode_dir, BoardSpec(), ConversionOptions(threads=1, keep_rgb=False))


@pytest.fixture(scope="module")
def reference(recording):
    return _convert(recording[1] / "canonical" / "ep")


def _frames_only(recording, name: str) -> Path:
    """A source folder holding the canonical frames (linked) and meta.json, without the tools' outputs."""
    _, root = recording
    src = root / "src" / name
    canon = root / "canonical" / "ep"
    for sub in ("rgb", "depth"):
        (src / sub).mkdir(parents=True, exist_ok=True)
        for p in (canon / sub).iterdir():
            if not (src / sub / p.name).exists():
                (src / sub / p.name).hardlink_to(p)
    shutil.copy(canon / "meta.json", src / "meta.json")
    return src


def _with_canonical(recording, name: str, keep: tuple[str, ...]) -> Path:
    """Frames plus the canonical files named in ``keep`` (hamer.npz, cotracker.npz, slam.txt)."""
    src = _frames_only(recording, name)
    for f in keep:
        shutil.copy(recording[1] / "canonical" / "ep" / f, src / f)
    return src


def _import_and_convert(recording, src: Path, options: ImportOptions, name: str):
    out = recording[1] / "imported" / name
    result = import_episode(src, out, options)
    return result, _convert(out)


def assert_agrees(got, ref, gripper_m=0.005, camera_m=0.002, camera_deg=0.2, flow_m=0.002):
    grip = np.linalg.norm(got.state[:, :3] - ref.state[:, :3], axis=1)
    assert grip.max() < gripper_m, grip.max()
    np.testing.assert_array_equal(got.state[:, 9], ref.state[:, 9])
    cam = np.linalg.norm(got.T_marker_cam[:, :3, 3] - ref.T_marker_cam[:, :3, 3], axis=1)
    rot = np.rad2deg(rotation_angle(got.T_marker_cam[:, :3, :3], ref.T_marker_cam[:, :3, :3]))
    assert cam.max() < camera_m and rot.max() < camera_deg, (cam.max(), rot.max())
    ind = ref.flow[..., feat.FLOW_INDICATOR] > 0.5
    np.testing.assert_array_equal(got.flow[..., feat.FLOW_INDICATOR] > 0.5, ind)
    flow = np.linalg.norm(got.flow[..., :3] - ref.flow[..., :3], axis=-1)
    assert flow[ind].max() < flow_m, flow[ind].max()


# ------------------------------------------------------------------------------------- tool writers: hands


def _virtual_translation(kp_rel_k213: np.ndarray, uv_k212: np.ndarray, focal: float, wh) -> np.ndarray:
    """The translation a network with ``focal`` and the principal point at the image centre gives a
    hand whose joints it sees at ``uv`` (least squares on x + t_x = u'(z + t_z))."""
    c = np.array([wh[0] / 2.0, wh[1] / 2.0])
    out = np.empty((len(kp_rel_k213), 3))
    for i, (kp, uv) in enumerate(zip(kp_rel_k213, uv_k212, strict=True)):
        n = (uv - c) / focal
        A = np.zeros((2 * len(kp), 3))
        b = np.zeros(2 * len(kp))
        A[0::2, 0], A[0::2, 2], b[0::2] = 1.0, -n[:, 0], n[:, 0] * kp[:, 2] - kp[:, 0]
        A[1::2, 1], A[1::2, 2], b[1::2] = 1.0, -n[:, 1], n[:, 1] * kp[:, 2] - kp[:, 1]
        out[i] = np.linalg.lstsq(A, b, rcond=None)[0]
    return out


def network_outputs(episode: RawEpisode, mirror_left: bool):
    """Per detected frame what HaMeR's / WiLoR's ``demo.py`` hold: root-relative keypoints of the
    right-hand model (left hands mirrored in x for HaMeR, flipped back by WiLoR's demo), and the full-image
    translation of its virtual camera (``scaled_focal_length = EXTRA.FOCAL_LENGTH / MODEL.IMAGE_SIZE *
    img_size.max()``, principal point at the image centre, as in ``cam_crop_to_full``)."""
    cam = episode.camera
    wh = (cam.width, cam.height)
    focal = network_focal_length(wh)  # 5000 / 256 * 320 = 6250 px against fx = 294 px
    frames = np.flatnonzero(episode.hand_valid)
    kp_cam = episode.keypoints_3d[frames]
    kp_rel = kp_cam - kp_cam[:, :1]
    uv, _ = cam.project(kp_cam)
    cam_t = _virtual_translation(kp_rel, uv, focal, wh)
    stored = kp_rel.copy()
    if mirror_left:
        stored[~episode.is_right[frames], :, 0] *= -1
    return frames, stored, cam_t, focal, wh


def _crop_camera(episode: RawEpisode, t: int, cam_t: np.ndarray, focal: float, wh) -> tuple:
    """A box around the hand's joints and the crop camera ``(s, tx, ty)`` that ``cam_crop_to_full``
    turns into ``cam_t``."""
    uv, _ = episode.camera.project(episode.keypoints_3d[t])
    center = uv.mean(axis=0)
    size = 1.2 * float(np.ptp(uv, axis=0).max())
    s = 2 * focal / (size * cam_t[2])
    pred_cam = np.array(
        [
            s,
            cam_t[0] - 2 * (center[0] - wh[0] / 2) / (size * s),
            cam_t[1] - 2 * (center[1] - wh[1] / 2) / (size * s),
        ]
    )
    np.testing.assert_allclose(
        cam_crop_to_full(pred_cam[None], center[None], np.array([size]), wh, focal)[0], cam_t
    )
    return pred_cam, center, size


def write_hamer_per_frame(episode: RawEpisode, folder: Path) -> None:
    """``hamer/<frame>.npz`` as one saves inside HaMeR's demo loop: the crop camera ``pred_cam`` with its
    box (``box_center``, ``box_size``), ``right``, the focal length and ``img_size``; ``cam_crop_to_full``
    is left to the importer (the docs' snippet saves ``pred_cam_t_full`` instead, see below)."""
    frames, stored, cam_t, focal, wh = network_outputs(episode, mirror_left=True)
    folder.mkdir(parents=True, exist_ok=True)
    for i, t in enumerate(frames):
        pred_cam, center, size = _crop_camera(episode, t, cam_t[i], focal, wh)
        np.savez(
            folder / f"{t:06d}.npz",
            pred_keypoints_3d=stored[i : i + 1].astype(np.float32),
            pred_cam=pred_cam[None].astype(np.float32),
            box_center=center[None].astype(np.float32),
            box_size=np.array([size], dtype=np.float32),
            right=np.array([float(episode.is_right[t])], dtype=np.float32),
            focal_length=np.float32(focal),
            img_size=np.array([wh], dtype=np.float32),
        )


def write_network_stacked(episode: RawEpisode, path: Path, mirror_left: bool) -> None:
    """One row per frame (``valid`` marks detections), ``pred_cam_t_full`` as the demos compute it."""
    frames, stored, cam_t, focal, wh = network_outputs(episode, mirror_left)
    T = episode.num_frames
    kp, t_full = np.zeros((T, 21, 3)), np.zeros((T, 3))
    kp[frames], t_full[frames] = stored, cam_t
    np.savez(
        path,
        pred_keypoints_3d=kp.astype(np.float32),
        pred_cam_t_full=t_full.astype(np.float32),
        is_right=episode.is_right,
        valid=episode.hand_valid,
        focal_length=np.float32(focal),
        img_size=np.array(wh),
    )


def write_egoavflow_pkl(episode: RawEpisode, path: Path) -> None:
    """``data_dict.pkl`` of the public code's ``estimate_hand_pose.py``: camera-frame joints of the
    detected frames only, un-mirrored, with their frame indices and sides."""
    frames = np.flatnonzero(episode.hand_valid)
    d = {
        "joint_c_3d_trajectory": episode.keypoints_3d[frames],
        "hand_detected_frame_indices": frames,
        "hand_side_trajectory": ["right" if episode.is_right[t] else "left" for t in frames],
    }
    path.write_bytes(pickle.dumps(d))


# -------------------------------------------------------------------------------- tests: hands


def test_hamer_network_focal_and_image_centre_are_refitted(recording, reference):
    """The pitfall: the demo's focal length (6250 px here) and the image centre as principal point. The
    refit to the real intrinsics puts the gripper within 5 mm of the canonical result."""
    episode, _ = recording
    src = _with_canonical(recording, "hamer", ("cotracker.npz", "slam.txt"))
    write_hamer_per_frame(episode, src / "hamer")
    found = detect(src)
    assert found["hands"][0] == "hamer"
    result, got = _import_and_convert(recording, src, ImportOptions(), "hamer")
    assert result.formats["hands"] == "hamer" and result.detected["hands"]
    assert 0 < result.hand_refit_rms_px < 5.0  # the demo's near-orthographic view of the hand vs the real one
    assert_agrees(got, reference)


def test_hamer_translation_taken_as_is_would_be_far_off(recording):
    """What the refit corrects: the demo's own camera-frame keypoints (keypoints + pred_cam_t_full)
    are metres away from the true hand."""
    episode, _ = recording
    frames, stored, cam_t, _, _ = network_outputs(episode, mirror_left=False)
    naive = stored + cam_t[:, None, :]
    err = np.linalg.norm(naive[:, 0] - episode.keypoints_3d[frames, 0], axis=1)
    assert np.median(err) > 5.0


def test_wilor_pre_mirrored_left_hands_are_not_mirrored_again(recording, reference):
    episode, _ = recording
    src = _with_canonical(recording, "wilor", ("cotracker.npz", "slam.txt"))
    write_network_stacked(episode, src / "wilor.npz", mirror_left=False)
    _, got = _import_and_convert(recording, src, ImportOptions(), "wilor")
    assert_agrees(got, reference)
    # The same file read as HaMeR's (left hands mirrored once more) puts the left-hand frames elsewhere.
    out = recording[1] / "imported" / "wilor_as_hamer"
    import_episode(src, out, ImportOptions(hands="hamer", hands_path=src / "wilor.npz"))
    kp = np.load(out / "hamer.npz")["keypoints_3d"]
    left = LEFT & episode.hand_valid
    err = np.linalg.norm(kp[left] - episode.keypoints_3d[left], axis=-1).max(axis=1)
    assert err.min() > 0.02


def test_egoavflow_pickle(recording, reference):
    episode, _ = recording
    src = _with_canonical(recording, "pkl", ("cotracker.npz", "slam.txt"))
    write_egoavflow_pkl(episode, src / "data_dict.pkl")
    result, got = _import_and_convert(recording, src, ImportOptions(), "pkl")
    assert result.formats["hands"] == "egoavflow-pkl"
    assert_agrees(got, reference)


def test_pickle_with_code_is_refused(recording, tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("ran",))

    src = _with_canonical(recording, "evil", ("cotracker.npz", "slam.txt"))
    (src / "data_dict.pkl").write_bytes(pickle.dumps({"joint_c_3d_trajectory": Evil()}))
    with pytest.raises(RawFormatError, match=r"data_dict\.pkl: -: unreadable.*not allowed"):
        import_episode(src, tmp_path / "ep", ImportOptions())


# ---------------------------------------------------------------------------- tool writers and tests: tracks


def write_cotracker_pt(episode: RawEpisode, path: Path, wh=None, save_size=True) -> None:
    """``pred_tracks, pred_visibility = cotracker(video, queries=...)`` saved with ``torch.save`` of a
    dict (CoTracker3's predictor shapes (B, T, N, 2) / (B, T, N)), tracked on a video of size ``wh``,
    with ``video_hw = video.shape[-2:]`` as the docs' saving snippet does (``save_size``)."""
    tracks = episode.tracks.copy()
    wh = wh or (episode.camera.width, episode.camera.height)
    if wh != (episode.camera.width, episode.camera.height):
        tracks[..., 0] = (tracks[..., 0] + 0.5) * wh[0] / episode.camera.width - 0.5
        tracks[..., 1] = (tracks[..., 1] + 0.5) * wh[1] / episode.camera.height - 0.5
    queries = np.concatenate([np.zeros((episode.num_points, 1)), tracks[0]], axis=1)
    saved = {
        "pred_tracks": torch.from_numpy(tracks[None].astype(np.float32)),
        "pred_visibility": torch.from_numpy(episode.visibility[None]),
        "queries": torch.from_numpy(queries[None].astype(np.float32)),
    }
    if save_size:
        saved["video_hw"] = torch.tensor([wh[1], wh[0]])
    torch.save(saved, path)


def write_egoavflow_zarr(episode: RawEpisode, path: Path) -> None:
    """The public code's episode zarr: ``dift_pixel_tracking_sequence`` (N, T, 3) at 256 x 256."""
    import zarr

    tracks = episode.tracks.copy()
    tracks[..., 0] = (tracks[..., 0] + 0.5) * 256 / episode.camera.width - 0.5
    tracks[..., 1] = (tracks[..., 1] + 0.5) * 256 / episode.camera.height - 0.5
    seq = np.concatenate([tracks, episode.visibility[..., None]], axis=-1).transpose(1, 0, 2)
    group = zarr.open_group(str(path), mode="w")
    group.create_array("dift_pixel_tracking_sequence", data=seq.astype(np.float32))


def test_cotracker_torch_save(recording, reference):
    episode, _ = recording
    src = _with_canonical(recording, "cotracker", ("hamer.npz", "slam.txt"))
    write_cotracker_pt(episode, src / "cotracker.pt")
    result, got = _import_and_convert(recording, src, ImportOptions(), "cotracker")
    assert result.formats["tracks"] == "cotracker"
    assert_agrees(got, reference)


def test_egoavflow_zarr_at_256_is_rescaled(recording, reference):
    episode, _ = recording
    src = _with_canonical(recording, "zarr", ("hamer.npz", "slam.txt"))
    write_egoavflow_zarr(episode, src / "episode.zarr")
    result, got = _import_and_convert(recording, src, ImportOptions(), "zarr")
    assert result.formats["tracks"] == "egoavflow-zarr"
    assert_agrees(got, reference)


def test_tracks_at_256_are_rescaled_and_without_their_size_refused(recording, reference, tmp_path):
    episode, _ = recording
    src = _with_canonical(recording, "cotracker256", ("hamer.npz", "slam.txt"))
    write_cotracker_pt(episode, src / "cotracker.pt", wh=(256, 256))
    _, got = _import_and_convert(recording, src, ImportOptions(), "cotracker256")
    assert_agrees(got, reference)
    write_cotracker_pt(episode, src / "cotracker.pt", wh=(256, 256), save_size=False)
    with pytest.raises(RawFormatError, match=r"cotracker\.pt: video_hw: .*pass --track-resolution WxH"):
        import_episode(src, tmp_path / "ep", ImportOptions())
    _, got = _import_and_convert(recording, src, ImportOptions(track_resolution=(256, 256)), "cotracker256b")
    assert_agrees(got, reference)


def test_tracks_beyond_the_image_are_refused(recording, tmp_path):
    episode, _ = recording
    src = _with_canonical(recording, "cotracker_big", ("hamer.npz", "slam.txt"))
    write_cotracker_pt(episode, src / "cotracker.pt", wh=(1280, 960), save_size=False)
    with pytest.raises(RawFormatError, match=r"outside the 320x240 image.*probably computed at another"):
        import_episode(src, tmp_path / "ep", ImportOptions(track_resolution=(320, 240)))


# ---------------------------------------------------------------------------- tool writers: trajectories


def _tum_rows(stamps: np.ndarray, T: np.ndarray) -> np.ndarray:
    return np.concatenate([stamps[:, None], T[:, :3, 3], matrix_to_quat_xyzw(T[:, :3, :3])], axis=1)


def write_tum(episode, path, frames, stamps=None, ns=False):
    """ORB-SLAM3 ``SaveTrajectoryTUM`` / ``SaveKeyFrameTrajectoryTUM`` (frames skipped when lost, or
    keyframes only), MASt3R-SLAM ``save_traj`` (t = frame / fps): ``t tx ty tz qx qy qz qw``."""
    t = T0 + frames / FPS if stamps is None else stamps
    rows = _tum_rows(t * (1e9 if ns else 1.0), episode.T_world_cam[frames])
    np.savetxt(path, rows, fmt="%.9f" if not ns else ["%.0f"] + ["%.9f"] * 7)


def write_droid_pth(episode, path, stride=3, keyframe_every=1):
    """DROID-SLAM ``demo.py --reconstruction_path``: ``torch.save`` of ``tstamps`` (indices of the
    stride-subsampled images), ``poses`` (K, 7) world-to-camera ``tx ty tz qx qy qz qw`` (lietorch
    order), ``images``, ``disps``, ``intrinsics``; monocular, so at its own scale."""
    frames = np.arange(0, episode.num_frames, stride)[::keyframe_every]
    T_cam_world = invert_transform(episode.T_world_cam[frames])
    scale = 0.37
    T_cam_world[:, :3, 3] *= scale
    poses = np.concatenate([T_cam_world[:, :3, 3], matrix_to_quat_xyzw(T_cam_world[:, :3, :3])], axis=1)
    torch.save(
        {
            "tstamps": torch.from_numpy((frames // stride).astype(np.float32)),
            "poses": torch.from_numpy(poses.astype(np.float32)),
            "disps": torch.ones(len(frames), 4, 4),
            "intrinsics": torch.tensor([[1.0, 1.0, 1.0, 1.0]] * len(frames)),
        },
        path,
    )


T_DEVICE_CAM = np.array(
    [[0.0, -1.0, 0.0, 0.01], [1.0, 0.0, 0.0, -0.05], [0.0, 0.0, 1.0, 0.02], [0.0, 0.0, 0.0, 1.0]]
)


def write_aria_closed_loop(episode, path):
    """Aria MPS ``closed_loop_trajectory.csv``: device poses at 1 kHz, microsecond stamps."""
    from scipy.spatial.transform import Rotation, Slerp

    t_frames = np.arange(episode.num_frames) / FPS
    t = np.arange(0.0, t_frames[-1] + 1e-9, 1e-3)
    T = episode.T_world_cam @ invert_transform(T_DEVICE_CAM)
    rot = Slerp(t_frames, Rotation.from_matrix(T[:, :3, :3]))(t).as_quat()
    pos = np.stack([np.interp(t, t_frames, T[:, :3, 3][:, k]) for k in range(3)], 1)
    cols = ["tx", "ty", "tz", "qx", "qy", "qz", "qw"]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["graph_uid", "tracking_timestamp_us", "utc_timestamp_ns"] + [f"{c}_world_device" for c in cols]
        )
        for ti, p, q in zip(t, pos, rot, strict=True):
            w.writerow(["0", round(ti * 1e6), 0, *p, *q])


def write_record3d_metadata(episode, path):
    """Record3D's ``metadata``: ``poses`` [qx qy qz qw tx ty tz] camera-to-world in ARKit axes, K
    column-major."""
    T_world_arkit = episode.T_world_cam @ T_ARKIT_OPENCV
    poses = np.concatenate([matrix_to_quat_xyzw(T_world_arkit[:, :3, :3]), T_world_arkit[:, :3, 3]], 1)
    cam = episode.camera
    meta = {
        "K": cam.K.T.reshape(-1).tolist(),
        "w": cam.width,
        "h": cam.height,
        "dw": cam.width // 4,
        "dh": cam.height // 4,
        "fps": FPS,
        "poses": poses.tolist(),
    }
    path.write_text(json.dumps(meta))


def _trajectory_case(name, episode, src):
    """Write the trajectory fixture ``name`` into ``src``; returns the import options."""
    every = np.arange(episode.num_frames)
    if name == "tum":
        write_tum(episode, src / "CameraTrajectory.txt", every, stamps=every / FPS)
        return ImportOptions()
    if name == "euroc":
        write_tum(episode, src / "f_dataset-CameraTrajectory.txt", every, stamps=every / FPS, ns=True)
        return ImportOptions()
    if name == "kitti":
        np.savetxt(src / "poses.txt", episode.T_world_cam[:, :3].reshape(-1, 12))
        return ImportOptions()
    if name == "matrices-w2c":
        np.save(src / "T_cam_world.npy", invert_transform(episode.T_world_cam))
        return ImportOptions(
            trajectory="matrices", trajectory_path=src / "T_cam_world.npy", trajectory_convention="w2c"
        )
    if name == "egoavflow-zarr":
        import zarr

        group = zarr.open_group(str(src / "episode.zarr"), mode="w")
        group.create_array("extrinsics_droid", data=episode.T_world_cam)  # the public code's (T, 4, 4)
        return ImportOptions()
    if name == "orb-keyframes":
        write_tum(episode, src / "KeyFrameTrajectory.txt", every[::2], stamps=every[::2] / FPS)
        return ImportOptions()
    if name == "mast3r":
        write_tum(episode, src / "mast3r.txt", every[::2], stamps=every[::2] / FPS)
        return ImportOptions(trajectory="mast3r")
    if name == "droid-pth":
        write_droid_pth(episode, src / "reconstruction.pth")
        return ImportOptions()
    if name == "aria-mps":
        write_aria_closed_loop(episode, src / "closed_loop_trajectory.csv")
        np.save(src / "T_device_cam.npy", T_DEVICE_CAM)
        return ImportOptions(device_to_camera=src / "T_device_cam.npy")
    if name == "record3d":
        write_record3d_metadata(episode, src / "r3d_metadata.json")
        return ImportOptions(trajectory="record3d", trajectory_path=src / "r3d_metadata.json")
    raise AssertionError(name)


TRAJECTORY_CASES = [
    "tum",
    "euroc",
    "kitti",
    "matrices-w2c",
    "egoavflow-zarr",
    "orb-keyframes",
    "mast3r",
    "droid-pth",
    "aria-mps",
    "record3d",
]


@pytest.mark.parametrize("name", TRAJECTORY_CASES)
def test_trajectory_formats(recording, reference, name):
    episode, _ = recording
    src = _with_canonical(recording, f"traj-{name}", ("hamer.npz", "cotracker.npz"))
    opts = _trajectory_case(name, episode, src)
    result, got = _import_and_convert(recording, src, opts, f"traj-{name}")
    assert result.formats["trajectory"] == name.replace("-w2c", "")
    assert_agrees(got, reference)


def test_tum_with_ten_percent_of_frames_missing(recording, reference):
    episode, _ = recording
    src = _with_canonical(recording, "tum-lost", ("hamer.npz", "cotracker.npz"))
    rng = np.random.default_rng(0)
    lost = rng.choice(np.arange(1, N_FRAMES - 1), size=N_FRAMES // 10, replace=False)
    kept = np.setdiff1d(np.arange(N_FRAMES), lost)
    write_tum(episode, src / "CameraTrajectory.txt", kept, stamps=kept / FPS)
    _, got = _import_and_convert(recording, src, ImportOptions(), "tum-lost")
    assert_agrees(got, reference)


def test_trajectory_gap_beyond_the_limit_names_the_frames(recording, tmp_path):
    episode, _ = recording
    src = _with_canonical(recording, "tum-gap", ("hamer.npz", "cotracker.npz"))
    kept = np.setdiff1d(np.arange(N_FRAMES), np.arange(20, 41))  # 0.7 s without a pose
    write_tum(episode, src / "CameraTrajectory.txt", kept, stamps=kept / FPS)
    with pytest.raises(
        RawFormatError, match=r"CameraTrajectory\.txt: frames: no pose for frames 20-40 \(in a gap"
    ):
        import_episode(src, tmp_path / "ep", ImportOptions())
    import_episode(src, tmp_path / "ep2", ImportOptions(max_gap_s=1.0))  # a longer limit accepts it


# ----------------------------------------------------------------------------------- recorder layouts


def write_timestamped_layout(episode: RawEpisode, src: Path, warmup: int) -> None:
    """The public EgoAVFlow recorder: ``color/<t>.png``, ``depth/<t>.png`` (t in seconds), ``K_color.txt``
    with one header line, ``association.txt`` (TUM associate.py order), ``metadata.json``, and
    ``warmup`` frames recorded before the demonstration (here: copies of the first frame)."""
    (src / "color").mkdir(parents=True)
    (src / "depth").mkdir()
    lines = []
    for i in range(warmup + episode.num_frames):
        t = T0 + i / FPS
        k = max(0, i - warmup)
        name = f"{t:.6f}.png"
        cv2.imwrite(str(src / "color" / name), episode.rgb[k][..., ::-1])
        cv2.imwrite(str(src / "depth" / name), episode.depth[k])
        lines.append(f"{t:.6f} color/{name} {t:.6f} depth/{name}")
    (src / "association.txt").write_text("\n".join(lines) + "\n")
    np.savetxt(src / "K_color.txt", episode.camera.K, header="K of the colour stream")
    (src / "metadata.json").write_text(json.dumps({"fps": FPS, "depth_scale": 0.001, "task": episode.task}))


def test_public_recorder_layout_with_warm_up_and_orb_slam_tum(recording, reference):
    """Timestamp-named frames paired by association.txt, K_color.txt, 5 warm-up frames for SLAM that
    the demonstration does not keep (--start-frame 5), ORB-SLAM3's TUM file in the recorder's clock
    (warm-up included), per-frame HaMeR files and CoTracker tracks counted from the first recorded frame."""
    episode, root = recording
    warm = 5
    src = root / "src" / "public"
    write_timestamped_layout(episode, src, warm)
    frames = np.arange(warm + N_FRAMES)
    T_all = np.concatenate([np.repeat(episode.T_world_cam[:1], warm, 0), episode.T_world_cam])
    np.savetxt(src / "CameraTrajectory.txt", _tum_rows(T0 + frames / FPS, T_all), fmt="%.9f")
    shifted = replace(
        episode,
        keypoints_3d=np.concatenate([np.zeros((warm, 21, 3)), episode.keypoints_3d]),
        hand_valid=np.concatenate([np.zeros(warm, bool), episode.hand_valid]),
        is_right=np.concatenate([np.ones(warm, bool), episode.is_right]),
        camera=episode.camera,
    )
    write_hamer_per_frame(shifted, src / "hamer")
    shifted.tracks = np.concatenate([np.repeat(episode.tracks[:1], warm, 0), episode.tracks])
    shifted.visibility = np.concatenate([np.repeat(episode.visibility[:1], warm, 0), episode.visibility])
    write_cotracker_pt(shifted, src / "cotracker.pt")
    found = detect(src)
    assert found["frames"][0] == "timestamped" and found["trajectory"][0] == "tum"
    result, got = _import_and_convert(recording, src, ImportOptions(start_frame=warm), "public")
    assert result.num_frames == N_FRAMES
    meta = json.loads((result.out / "meta.json").read_text())
    assert meta["task"] == episode.task and meta["source_frame_indices"][0] == warm
    assert meta["frame_timestamps_s"][0] == pytest.approx(T0 + warm / FPS)
    assert PinholeCamera.from_dict(meta["camera"]) == episode.camera
    assert_agrees(got, reference)


def test_record3d_frames_upsample_the_depth_and_read_k_column_major(recording, tmp_path):
    """Record3D's export: ``rgbd/<i>.jpg``, ``rgbd/<i>.depth`` float32 metres at a quarter of the colour
    size, ``metadata`` with K column-major."""
    episode, _ = recording
    src = tmp_path / "r3d"
    (src / "rgbd").mkdir(parents=True)
    write_record3d_metadata(episode, src / "metadata")
    dw, dh = episode.camera.width // 4, episode.camera.height // 4
    low = []
    for i in range(3):
        cv2.imwrite(str(src / "rgbd" / f"{i}.jpg"), episode.rgb[i][..., ::-1])
        d = cv2.resize(episode.depth[i].astype(np.float32) * 0.001, (dw, dh), interpolation=cv2.INTER_NEAREST)
        (src / "rgbd" / f"{i}.depth").write_bytes(d.astype(np.float32).tobytes())
        low.append(d)
    shutil.copy(_with_canonical(recording, "r3d-c", ("hamer.npz", "cotracker.npz")) / "hamer.npz", src)
    np.savez(src / "cotracker.npz", tracks=episode.tracks[:3], visibility=episode.visibility[:3])
    hands = np.load(src / "hamer.npz")
    np.savez(
        src / "hamer.npz",
        keypoints_3d=hands["keypoints_3d"][:3],
        valid=hands["valid"][:3],
        is_right=hands["is_right"][:3],
    )
    result = import_episode(src, tmp_path / "out" / "ep", ImportOptions(task="pick"))
    assert result.formats == {
        "frames": "record3d",
        "hands": "canonical",
        "tracks": "canonical",
        "trajectory": "record3d",
    }
    meta = json.loads((tmp_path / "out" / "ep" / "meta.json").read_text())
    assert PinholeCamera.from_dict(meta["camera"]) == episode.camera
    depth = cv2.imread(str(tmp_path / "out" / "ep" / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert depth.shape == (episode.camera.height, episode.camera.width) and depth.dtype == np.uint16
    expected = cv2.resize(
        low[1], (episode.camera.width, episode.camera.height), interpolation=cv2.INTER_NEAREST
    )
    np.testing.assert_array_equal(depth, np.rint(expected * 1000).astype(np.uint16))
    T = np.loadtxt(tmp_path / "out" / "ep" / "slam.txt")
    np.testing.assert_allclose(T[:, :3], episode.T_world_cam[:3, :3, 3], atol=1e-6)


def test_cli_prints_the_detection_and_writes_the_board(recording, capsys):
    episode, root = recording
    src = _with_canonical(recording, "cli", ("cotracker.npz",))
    write_hamer_per_frame(episode, src / "hamer")
    write_droid_pth(episode, src / "reconstruction.pth")
    out = root / "cli_raw" / "ep"
    assert import_cli.main(["--src", str(src), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "hands=hamer (detected: hamer)" in printed and "trajectory=droid-pth (detected" in printed
    assert (root / "cli_raw" / "board.json").is_file()
    assert import_cli.main(["--src", str(src), "--out", str(out), "--trajectory", "tum"]) == 2
    assert "missing file for --trajectory tum" in capsys.readouterr().err


# ------------------------------------------------------------------- the docs' saving snippets, run


def _doc_snippets() -> list[str]:
    """The python blocks of docs/raw_format.md's "Saving snippets" section, in order."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "raw_format.md").read_text()
    section = text[text.index("### Saving snippets") :]
    section = section[: section.index("\n## ")]
    return [block.split("```", 1)[0] for block in section.split("```python\n")[1:]]


def test_hamer_saving_snippet_output_imports(recording, reference):
    """The HaMeR snippet run per frame with HaMeR's batch keys and model outputs (left hands: the crop
    camera's tx of the mirrored crop, keypoints of the right-hand model) and HaMeR's cam_crop_to_full."""
    from types import SimpleNamespace

    episode, _ = recording
    snippet = _doc_snippets()[0]
    src = _with_canonical(recording, "hamer-snippet", ("cotracker.npz", "slam.txt"))
    out_dir = src / "hamer"
    out_dir.mkdir()
    frames, stored, cam_t, focal, wh = network_outputs(episode, mirror_left=True)
    model_cfg = SimpleNamespace(
        EXTRA=SimpleNamespace(FOCAL_LENGTH=5000.0), MODEL=SimpleNamespace(IMAGE_SIZE=256)
    )

    def cam_crop_to_full_torch(cam, center, size, img_size, f):
        return torch.from_numpy(
            cam_crop_to_full(cam.numpy(), center.numpy(), size.numpy(), tuple(img_size[0].tolist()), float(f))
        )

    for i, t in enumerate(frames):
        pred_cam, center, size = _crop_camera(episode, t, cam_t[i], focal, wh)
        right = float(episode.is_right[t])
        raw_cam = pred_cam * [1.0, 2 * right - 1, 1.0]  # the network's camera of the (mirrored) crop
        batch = {
            "right": torch.tensor([right]),
            "box_center": torch.tensor(center[None]),
            "box_size": torch.tensor([size]),
            "img_size": torch.tensor([wh], dtype=torch.float32),
        }
        outputs = {
            "pred_cam": torch.tensor(raw_cam[None]),
            "pred_keypoints_3d": torch.tensor(stored[i : i + 1]),
        }
        namespace = {
            "dataloader": [batch],
            "recursive_to": lambda b, d: b,
            "device": "cpu",
            "model": lambda b, o=outputs: o,
            "model_cfg": model_cfg,
            "cam_crop_to_full": cam_crop_to_full_torch,
            "img_path": f"{t:06d}.jpg",
            "out_dir": out_dir,
            "torch": torch,
            "np": np,
            "Path": Path,
        }
        exec(snippet, namespace)
    assert len(list(out_dir.glob("*.npz"))) == len(frames)
    _, got = _import_and_convert(recording, src, ImportOptions(hands="hamer"), "hamer-snippet")
    assert_agrees(got, reference)


def test_cotracker_saving_snippet_output_imports(recording, reference):
    """The CoTracker snippet with a 256 x 256 video: the saved video_hw rescales the tracks."""
    episode, root = recording
    snippet = _doc_snippets()[1]
    src = _with_canonical(recording, "cotracker-snippet", ("hamer.npz", "slam.txt"))
    scaled = root / "scratch" / "c.pt"
    scaled.parent.mkdir(exist_ok=True)
    write_cotracker_pt(episode, scaled, wh=(256, 256))
    saved = torch.load(scaled, weights_only=True)
    namespace = {
        "cotracker": lambda video, queries: (saved["pred_tracks"], saved["pred_visibility"]),
        "video": torch.zeros((1, N_FRAMES, 3, 256, 256), dtype=torch.uint8),
        "queries": saved["queries"][0],
        "out_dir": src,
        "torch": torch,
    }
    exec(snippet, namespace)
    _, got = _import_and_convert(recording, src, ImportOptions(), "cotracker-snippet")
    assert_agrees(got, reference)
