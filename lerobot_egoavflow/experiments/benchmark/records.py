"""The benchmark's episode records (one JSON line per finished episode in ``<task>/eval*/<method>.jsonl``)
and the JSON files of a results folder.

Every record carries :data:`SCHEMA_VERSION`. Records without one are version 1, the format before the
version was written; :func:`read_records` reads them as the current format (the fields they lack set to
what a record says when a field was not logged), so folders made before still resume and aggregate.
"""

import json
import os
import tempfile
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np

# The version of the episode record; it changes whenever a field is added, removed or changes meaning.
# 1: records without a ``schema_version`` (some lack the fields of RECORD_V1_LATER_FIELDS).
# 2: ``schema_version`` written; every field of EpisodeRecord but RECORD_V2_LATER_FIELDS present.
# 3: ``success_object_seen`` added (the "object remains visible" criterion, occlusion counted).
SCHEMA_VERSION = 3
# The version of ``results.json``'s format, likewise (2: the one-point criterion's counts, intervals and
# ratio, and per task the baselines' trained policies).
RESULTS_SCHEMA_VERSION = 2

FAILURE_CATEGORIES = ("grasp_failure", "out_of_view", "object_pose_failure")  # section V-D, chronological


class ReplanRecord(TypedDict):
    """What one replan decided and what its executed steps realised."""

    t: int  # control step of the replan
    view_sampling: str  # "svdd" or "prior"
    executed_steps: int  # steps executed from this plan before the next replan (or the episode's end)
    realised_r_vis: float | None  # mean R_vis over those steps
    realised_visible_fraction: float | None  # mean visible share of the object's points over those steps
    flow_error_m: float | None  # mean distance of f's predicted flow to the true object points
    # SVDD replans only:
    reward: NotRequired[float | None]  # the chosen trajectory's reward
    terms: NotRequired[dict[str, float]]  # its reward terms (vis, close, margin, safe)
    final_candidate_rewards: NotRequired[list[float]]  # the M candidates' rewards at the last step
    candidate_reward_max: NotRequired[list[float]]  # per denoising step, the best candidate's reward
    candidate_reward_min: NotRequired[list[float]]  # per denoising step, the worst candidate's reward


class EpisodeRecord(TypedDict):
    """One evaluation episode: its outcome, per-step visibility and every replan."""

    schema_version: int  # SCHEMA_VERSION of the code that wrote it
    task: str
    method: str  # one of config.METHODS: a view strategy or a robot-policy baseline
    seed: int  # the episode's seed (the same episode for every method)
    fixed_view: int | None  # the library view the camera was held at ("fixed" only)
    success: bool  # placed with the object in view throughout (the strict criterion)
    success_in_image: bool | None  # placed with the object inside the image throughout, occlusion ignored
    # Placed with at least one of the object's query points visible (inside the image, unoccluded) at
    # every step: the paper's "the object remains visible throughout the episode" read literally
    # (None: written before it was logged).
    success_object_seen: bool | None
    task_achieved: bool | None  # placed, whatever the visibility
    failure: str  # one of FAILURE_CATEGORIES, or "none"
    steps: int  # control steps run
    r_vis_mean: float  # mean visibility reward over the episode
    min_visible_fraction: float  # the lowest visible share of the object's points at any step
    visible_fraction: list[float]  # per step, the visible share of the object's points (3 decimals)
    in_view_threshold: float | None  # the visible share a step needs to count as "in view"
    camera_unreachable_share: float  # share of steps whose camera pose the Z1's IK could not reach
    gripper_unreachable_share: float  # likewise for the WidowX's gripper pose
    camera_ik_error_mean: float  # mean camera IK residual
    sight_counts: dict[str, int] | None  # the object's point-steps per sight category (SIGHT_CATEGORIES)
    replans: list[ReplanRecord]
    n_action_steps: int | None  # H, steps executed per plan (None: not logged)
    oracle_tracking: bool  # the policy observed perfect tracking
    torch_threads: int | None  # torch threads of the evaluation (they decide the sampled plans in detail)
    wall_s: float  # the episode's wall time


# Fields added while records carried no version, and what a version-1 record without them says.
RECORD_V1_LATER_FIELDS: dict[str, Any] = {
    "success_in_image": None,
    "task_achieved": None,
    "in_view_threshold": None,
    "sight_counts": None,
    "n_action_steps": None,
    "oracle_tracking": False,  # evaluated before the option existed: the policy's own tracking
    "torch_threads": None,
}
# Fields added in version 3, and what an older record says for them ("not logged").
RECORD_V2_LATER_FIELDS: dict[str, Any] = {"success_object_seen": None}


def upgrade_record(raw: dict, where: str) -> EpisodeRecord:
    """``raw`` (a parsed line of any version) as a current :class:`EpisodeRecord`; ``where`` names the
    line in errors."""
    version = raw.get("schema_version", 1)
    if not isinstance(version, int) or not 1 <= version <= SCHEMA_VERSION:
        raise ValueError(
            f"{where}: schema_version {version!r} is not one this code reads (1..{SCHEMA_VERSION}); "
            "a newer lerobot-egoavflow wrote it"
        )
    record = dict(raw)
    if version == 1:
        # In the order the current code writes: a whole version-1 record upgrades to the same line.
        record = {"schema_version": SCHEMA_VERSION, **raw}
        for field, value in RECORD_V1_LATER_FIELDS.items():
            record.setdefault(field, value)
    if version <= 2:
        record["schema_version"] = SCHEMA_VERSION
        for field, value in RECORD_V2_LATER_FIELDS.items():
            record.setdefault(field, value)
    missing = [k for k in EpisodeRecord.__required_keys__ if k not in record]
    if missing:
        raise ValueError(
            f"{where}: episode record (schema version {version}) lacks {', '.join(sorted(missing))}"
        )
    return record  # type: ignore[return-value]


def read_records(path: Path) -> list[EpisodeRecord]:
    """The finished episodes in a ``.jsonl``, as current records (a line cut by a crash is dropped, and
    redone)."""
    if not path.exists():
        return []
    records = []
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            raw = json.loads(line)
        except json.JSONDecodeError:
            continue
        records.append(upgrade_record(raw, f"{path}:{i}"))
    return records


def append_record(path: Path, record: EpisodeRecord) -> None:
    """Add one finished episode to its ``.jsonl``."""
    with path.open("a") as f:
        f.write(json.dumps(record, default=json_default) + "\n")


def write_records(path: Path, records: list[EpisodeRecord]) -> None:
    """Replace a ``.jsonl``'s content atomically (drops a torn line; upgraded records stay upgraded)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r, default=json_default) + "\n" for r in records))
    tmp.replace(path)


def write_json(path: Path, data: Any) -> None:
    """Write atomically: a crash never leaves half a file behind, and processes writing the same file
    at once (one benchmark process per task shares ``config.json``) each replace it whole."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(data, indent=2, default=json_default) + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def json_default(x: Any) -> Any:
    """numpy scalars and arrays, and paths, as JSON."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
