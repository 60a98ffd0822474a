"""Hand keypoints as HaMeR, WiLoR and the public EgoAVFlow code hold them -> camera-frame keypoints.

HaMeR's and WiLoR's demos place the hand with a virtual camera: the network's focal length
(``EXTRA.FOCAL_LENGTH / MODEL.IMAGE_SIZE * max(W, H)``, thousands of pixels) and the principal point
at the image centre. The keypoints are therefore projected into the image with that virtual camera
(that is where the network put them) and the hand's pose is refitted to those 21 pixels with the real
intrinsics (``cv2.solvePnP``, as the public EgoAVFlow code does), so neither the network's focal
length nor its principal point reaches the dataset.

Mirroring is a property of each format (:data:`HAND_FORMATS`), never guessed from the data:
HaMeR's keypoints of left hands are those of the right-hand model on the mirrored crop (x flipped);
WiLoR's demo and the EgoAVFlow pickle store left hands already flipped back.
"""

from __future__ import annotations

import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np

from lerobot_egoavflow.errors import RawFormatError
from lerobot_egoavflow.geometry.camera import PinholeCamera

N_JOINTS = 21
HAND_FORMATS = {
    "hamer": "HaMeR demo outputs per frame (hamer/<frame>.npz) or stacked (hamer.npz): pred_keypoints_3d, "
    "pred_cam_t_full (or pred_cam + box_center + box_size), right | is_right, focal_length, img_size; "
    "left hands stored mirrored (right-hand model)",
    "wilor": "WiLoR demo outputs, same arrays (wilor/<frame>.npz or wilor.npz); left hands already "
    "flipped back",
    "egoavflow-pkl": "the public EgoAVFlow code's data_dict.pkl: joint_c_3d_trajectory (K, 21, 3) in the "
    "camera frame, hand_detected_frame_indices, hand_side_trajectory; un-mirrored",
    "canonical": "hamer.npz of the raw layout (keypoints_3d, valid, is_right)",
}
MIRRORED_LEFT = {"hamer": True, "wilor": False}  # left-hand keypoints stored mirrored in x


@dataclass
class Hands:
    keypoints_3d: np.ndarray  # (T, 21, 3) camera frame, metres (0 where no hand)
    valid: np.ndarray  # (T,) bool
    is_right: np.ndarray  # (T,) bool
    refit_rms_px: float = 0.0  # RMS reprojection error of the refit, pixels (0: no refit)


def _fail(file: str, field: str, reason: str) -> RawFormatError:
    return RawFormatError(None, file, field, reason)


def network_focal_length(
    image_wh: tuple[int, int], focal_length: float = 5000.0, image_size: int = 256
) -> float:
    """HaMeR's / WiLoR's ``scaled_focal_length``: ``EXTRA.FOCAL_LENGTH / MODEL.IMAGE_SIZE * max(W, H)``."""
    return focal_length / image_size * max(image_wh)


def cam_crop_to_full(
    pred_cam_k3: np.ndarray,
    box_center_k2: np.ndarray,
    box_size_k: np.ndarray,
    image_wh: tuple[int, int],
    focal: float,
) -> np.ndarray:
    """Full-image translation from the crop camera ``(s, tx, ty)``, as HaMeR's ``cam_crop_to_full``."""
    w, h = image_wh
    s, tx, ty = pred_cam_k3[:, 0], pred_cam_k3[:, 1], pred_cam_k3[:, 2]
    bs = box_size_k * s + 1e-9
    tz = 2 * focal / bs
    return np.stack(
        [tx + 2 * (box_center_k2[:, 0] - w / 2.0) / bs, ty + 2 * (box_center_k2[:, 1] - h / 2.0) / bs, tz], 1
    )


def refit_to_camera(
    kp_k213: np.ndarray,
    uv_k212: np.ndarray,
    t_guess_k3: np.ndarray,
    camera: PinholeCamera,
    rotation: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame keypoints whose projections with the real ``camera`` best match ``uv``, and the RMS
    reprojection error per hand in pixels.

    The translation is the linear least-squares solution of ``x + t_x = u' (z + t_z)``,
    ``y + t_y = v' (z + t_z)`` over the 21 joints (``u', v'`` normalised with the real intrinsics), which
    keeps the network's hand orientation; with ``rotation`` the pose is then refined with
    ``cv2.solvePnP`` (iterative, from that translation), which also turns the hand.
    """
    out = np.empty_like(kp_k213, dtype=np.float64)
    rms = np.empty(len(kp_k213))
    K = camera.K
    for i, (kp, uv) in enumerate(zip(kp_k213, uv_k212, strict=True)):
        n = (uv - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
        A = np.zeros((2 * len(kp), 3))
        b = np.empty(2 * len(kp))
        A[0::2, 0], A[0::2, 2], b[0::2] = 1.0, -n[:, 0], n[:, 0] * kp[:, 2] - kp[:, 0]
        A[1::2, 1], A[1::2, 2], b[1::2] = 1.0, -n[:, 1], n[:, 1] * kp[:, 2] - kp[:, 1]
        t = np.linalg.lstsq(A, b, rcond=None)[0]
        if t[2] <= 0:
            t = np.asarray(t_guess_k3[i], dtype=np.float64)
        R = np.eye(3)
        if rotation:
            ok, rvec, tvec = cv2.solvePnP(
                kp.astype(np.float64),
                uv.astype(np.float64),
                K,
                None,
                np.zeros(3),
                t.copy(),
                True,
                cv2.SOLVEPNP_ITERATIVE,
            )
            if ok:
                R, t = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        out[i] = kp @ R.T + t
        proj = out[i, :, :2] / out[i, :, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
        rms[i] = float(np.sqrt(np.mean(np.sum((proj - uv) ** 2, axis=1))))
    return out, rms


def _right_flags(a: dict[str, Any], file: str, n: int) -> np.ndarray:
    for key in ("is_right", "right"):
        if key in a:
            r = np.asarray(a[key]).reshape(-1)
            if len(r) != n:
                raise _fail(file, key, f"{len(r)} values for {n} hands")
            return r.astype(np.float64) > 0.5
    raise _fail(file, "right | is_right", f"missing array (found {sorted(a)})")


def _network_to_camera(
    a: dict[str, Any], file: str, fmt: str, camera: PinholeCamera, image_wh: tuple[int, int] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One file's hands (K of them) -> camera-frame keypoints, is_right, refit RMS."""
    if "pred_keypoints_3d" not in a:
        raise _fail(file, "pred_keypoints_3d", f"missing array (found {sorted(a)})")
    kp = np.asarray(a["pred_keypoints_3d"], dtype=np.float64).reshape(-1, N_JOINTS, 3)
    k = len(kp)
    right = _right_flags(a, file, k)
    wh = tuple(int(v) for v in np.asarray(a["img_size"]).reshape(-1)[:2]) if "img_size" in a else image_wh
    if wh is None:
        wh = (camera.width, camera.height)
    focal = (
        float(np.asarray(a["focal_length"]).reshape(-1)[0])
        if "focal_length" in a
        else network_focal_length(wh)
    )
    if "pred_cam_t_full" in a:
        cam_t = np.asarray(a["pred_cam_t_full"], dtype=np.float64).reshape(-1, 3)
    elif {"pred_cam", "box_center", "box_size"} <= set(a):
        cam_t = cam_crop_to_full(
            np.asarray(a["pred_cam"], dtype=np.float64).reshape(-1, 3),
            np.asarray(a["box_center"], dtype=np.float64).reshape(-1, 2),
            np.asarray(a["box_size"], dtype=np.float64).reshape(-1),
            wh,
            focal,
        )
    else:
        raise _fail(file, "pred_cam_t_full | pred_cam+box_center+box_size", f"missing (found {sorted(a)})")
    if len(cam_t) != k:
        raise _fail(file, "pred_cam_t_full", f"{len(cam_t)} translations for {k} hands")
    for name, arr in (("pred_keypoints_3d", kp), ("pred_cam_t_full", cam_t)):
        if not np.isfinite(arr).all():
            raise _fail(file, name, "NaN or inf values")
    if MIRRORED_LEFT[fmt]:
        kp = kp.copy()
        kp[..., 0] *= np.where(right, 1.0, -1.0)[:, None]
    if wh != (camera.width, camera.height):
        raise _fail(
            file,
            "img_size",
            f"{wh[0]}x{wh[1]}, the colour images are {camera.width}x{camera.height}",
        )
    # Where the network put the joints in the image: its virtual camera (focal, image centre).
    virtual = kp + cam_t[:, None, :]
    if "pred_keypoints_2d_full" in a:
        uv = np.asarray(a["pred_keypoints_2d_full"], dtype=np.float64).reshape(k, N_JOINTS, 2)
    else:
        uv = virtual[..., :2] / virtual[..., 2:3] * focal + np.array([wh[0] / 2.0, wh[1] / 2.0])
    t_guess = cam_t * np.array([1.0, 1.0, camera.fx / focal])
    cam_kp, rms = refit_to_camera(kp, uv, t_guess, camera)
    return cam_kp, right, rms


def _load_npz(path: Path, name: str) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # numpy/zip raise many types for damaged files
        raise _fail(name, "-", f"unreadable ({type(e).__name__}: {e})") from e


def read_network_hands(
    path: Path, fmt: str, camera: PinholeCamera, frame_indices: np.ndarray, n_source_frames: int
) -> Hands:
    """HaMeR / WiLoR outputs: a folder of ``<frame>.npz`` (a missing file = no hand) or one stacked
    ``.npz`` with one row per source frame (optional ``valid``). With several hands in a frame the
    first right hand is kept, else the first."""
    per_frame: dict[int, tuple[np.ndarray, bool, float]] = {}
    if path.is_dir():
        for p in sorted(path.glob("*.npz")):
            if not re.fullmatch(r"\d+", p.stem):
                continue
            t = int(p.stem)
            name = f"{path.name}/{p.name}"
            if t >= n_source_frames:
                raise _fail(name, "-", f"frame {t} beyond the {n_source_frames} colour frames")
            a = _load_npz(p, name)
            if np.asarray(a.get("pred_keypoints_3d", np.zeros((1,)))).size == 0:
                continue
            kp, right, rms = _network_to_camera(a, name, fmt, camera, None)
            pick = int(np.argmax(right)) if right.any() else 0
            per_frame[t] = (kp[pick], bool(right[pick]), float(rms[pick]))
    else:
        a = _load_npz(path, path.name)
        kp_all = np.asarray(a.get("pred_keypoints_3d", np.zeros((0, N_JOINTS, 3))))
        n = len(kp_all)
        if n != n_source_frames:
            raise _fail(
                path.name, "pred_keypoints_3d", f"{n} rows, the recording has {n_source_frames} frames"
            )
        valid = np.asarray(a["valid"]).astype(bool).reshape(-1) if "valid" in a else np.ones(n, dtype=bool)
        rows = np.flatnonzero(valid)
        per_call = ("img_size", "focal_length")  # one value for the whole file
        sub = {k: (v if k in per_call or np.ndim(v) == 0 else np.asarray(v)[rows]) for k, v in a.items()}
        kp, right, rms = _network_to_camera(sub, path.name, fmt, camera, None)
        per_frame = {int(t): (kp[i], bool(right[i]), float(rms[i])) for i, t in enumerate(rows)}
    return _select(per_frame, frame_indices, path.name)


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickles builtins and numpy arrays only (a pickle can otherwise run arbitrary code)."""

    ALLOWED: ClassVar[set[tuple[str, str]]] = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("collections", "OrderedDict"),
        ("builtins", "set"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name} is not allowed (numpy arrays and builtins only)")


def read_egoavflow_pkl(path: Path, frame_indices: np.ndarray) -> Hands:
    """The public EgoAVFlow code's ``data_dict.pkl`` (camera-frame joints of the detected frames)."""
    try:
        with path.open("rb") as f:
            d = _NumpyOnlyUnpickler(f).load()
    except Exception as e:  # pickle raises many types for damaged or foreign files
        raise _fail(path.name, "-", f"unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(d, dict):
        raise _fail(path.name, "-", "must hold a dict")
    for key in ("joint_c_3d_trajectory", "hand_detected_frame_indices"):
        if key not in d:
            raise _fail(path.name, key, f"missing key (found {sorted(d)})")
    kp = np.asarray(d["joint_c_3d_trajectory"], dtype=np.float64)
    idx = np.asarray(d["hand_detected_frame_indices"]).astype(np.int64).reshape(-1)
    if kp.ndim != 3 or kp.shape[1:] != (N_JOINTS, 3) or len(kp) != len(idx):
        raise _fail(path.name, "joint_c_3d_trajectory", f"shape {kp.shape}, expected ({len(idx)}, 21, 3)")
    if not np.isfinite(kp).all():
        raise _fail(path.name, "joint_c_3d_trajectory", "NaN or inf values")
    sides = d.get("hand_side_trajectory", ["right"] * len(idx))
    right = np.array([_is_right_side(s, path.name) for s in sides])
    if len(right) != len(idx):
        raise _fail(path.name, "hand_side_trajectory", f"{len(right)} values for {len(idx)} detections")
    per_frame = {int(t): (kp[i], bool(right[i]), 0.0) for i, t in enumerate(idx)}
    return _select(per_frame, frame_indices, path.name)


def _is_right_side(side: Any, file: str) -> bool:
    if isinstance(side, str | bytes):
        s = side.decode() if isinstance(side, bytes) else side
        if s.lower() in ("right", "r"):
            return True
        if s.lower() in ("left", "l"):
            return False
        raise _fail(file, "hand_side_trajectory", f"unknown side {s!r} (expected right/left)")
    return bool(np.asarray(side).reshape(-1)[0])


def read_canonical_hands(path: Path, frame_indices: np.ndarray) -> Hands:
    a = _load_npz(path, path.name)
    for key in ("keypoints_3d", "is_right"):
        if key not in a:
            raise _fail(path.name, key, f"missing array (found {sorted(a)})")
    kp = np.asarray(a["keypoints_3d"], dtype=np.float64)
    valid = np.asarray(a.get("valid", np.ones(len(kp), dtype=bool))).astype(bool)
    per_frame = {int(t): (kp[t], bool(a["is_right"][t]), 0.0) for t in np.flatnonzero(valid)}
    return _select(per_frame, frame_indices, path.name)


def _select(
    per_frame: dict[int, tuple[np.ndarray, bool, float]], frame_indices: np.ndarray, file: str
) -> Hands:
    T = len(frame_indices)
    kp = np.zeros((T, N_JOINTS, 3))
    valid = np.zeros(T, dtype=bool)
    right = np.zeros(T, dtype=bool)
    rms = []
    for i, t in enumerate(frame_indices):
        if int(t) in per_frame:
            kp[i], right[i], r = per_frame[int(t)]
            valid[i] = True
            rms.append(r)
    if not valid.any():
        raise _fail(file, "-", "no hand detection in the kept frames")
    return Hands(kp, valid, right, float(np.sqrt(np.mean(np.square(rms)))) if rms else 0.0)
