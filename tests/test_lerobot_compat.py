"""Every use of LeRobot internals goes through ``lerobot_egoavflow.lerobot_compat``: each touch works on
the installed LeRobot, its import-time check fails loudly when the internal is gone, and no other
source file reaches into LeRobot's private names or replaces a LeRobot module attribute."""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

import datasets
import lerobot
import lerobot.datasets.aggregate as lerobot_aggregate
import lerobot.datasets.dataset_writer as lerobot_dataset_writer
import lerobot.datasets.factory as lerobot_factory
import lerobot.datasets.io_utils as lerobot_io_utils
import lerobot.datasets.video_utils as lerobot_video_utils
import numpy as np
import pandas as pd
import pyarrow
import pyarrow.parquet as pq
import pytest
from lerobot.configs import PreTrainedConfig
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig
from lerobot_egoavflow.policies.egoavflow.frame_cache import FrameCache
from PIL import Image
from policy_dataset import make_policy_dataset

from lerobot_egoavflow import lerobot_compat

REPO = Path(__file__).resolve().parents[1]
# The shipped code and the benchmarks; the tests may look inside LeRobot to test these touches.
SOURCE_DIRS = ("lerobot_egoavflow", "conversion", "policies", "configs", "benchmarks")
SOURCE_FILES = ("lerobot_policy_egoavflow.py",)
COMPAT = REPO / "lerobot_egoavflow" / "lerobot_compat.py"
OWNERS = ("self", "cls")  # a private name on these is the class's own


def test_every_check_passes_on_the_installed_lerobot():
    assert len(lerobot_compat.CHECKS) == 5
    for check in lerobot_compat.CHECKS:
        check()


@pytest.mark.parametrize(
    ("check", "break_it"),
    [
        (
            lerobot_compat._check_make_dataset,
            lambda mp: mp.setattr(lerobot_factory, "make_train_eval_datasets", lambda cfg: (None, None)),
        ),
        (lerobot_compat._check_make_dataset, lambda mp: mp.delattr(lerobot_factory, "make_dataset")),
        (
            lerobot_compat._check_streaming_encoder,
            lambda mp: mp.setattr(lerobot_dataset_writer.DatasetWriter, "__init__", lambda self: None),
        ),
        (
            lerobot_compat._check_streaming_encoder,
            lambda mp: mp.setattr(lerobot_video_utils.StreamingVideoEncoder, "__init__", lambda self: None),
        ),
        (lerobot_compat._check_embed_images, lambda mp: mp.delattr(lerobot_io_utils, "embed_images")),
        (
            lerobot_compat._check_embed_images,
            lambda mp: mp.setattr(lerobot_dataset_writer, "embed_images", lambda ds: ds),
        ),
        (
            lerobot_compat._check_aggregate_parquet_writer,
            lambda mp: mp.delattr(lerobot_aggregate, "to_parquet_one_row_group_per_episode"),
        ),
        (
            lerobot_compat._check_aggregate_parquet_writer,
            lambda mp: mp.setattr(lerobot_aggregate, "append_or_create_parquet_file", lambda *a: None),
        ),
        (
            lerobot_compat._check_config_from_pretrained,
            lambda mp: mp.setattr(PreTrainedConfig, "from_pretrained", classmethod(lambda cls, path: None)),
        ),
    ],
)
def test_a_missing_internal_is_a_clear_error(check, break_it, monkeypatch):
    break_it(monkeypatch)
    with pytest.raises(lerobot_compat.LeRobotCompatError, match=r"LeRobot \S+ lacks .*LeRobot 0\.6\.1"):
        check()


def test_the_check_runs_at_import(monkeypatch):
    """A fresh copy of the module (the real one stays as it is) refuses to import without the internal."""
    import importlib.util

    monkeypatch.delattr(lerobot_io_utils, "embed_images")
    spec = importlib.util.spec_from_file_location("lerobot_compat_copy", COMPAT)
    with pytest.raises(
        ImportError, match=r"LeRobot 0\.6\.1 lacks lerobot\.datasets\.io_utils\.embed_images"
    ) as err:
        spec.loader.exec_module(importlib.util.module_from_spec(spec))
    assert type(err.value).__name__ == "LeRobotCompatError"


# ---------------------------------------------------------------------------- training dataset hook


@pytest.fixture(scope="module")
def policy_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("compat") / "dataset"
    make_policy_dataset(root, n_episodes=2, n_frames=12)
    return root


def test_lerobot_train_gets_the_egoavflow_training_dataset(policy_root):
    """``lerobot-train`` builds its dataset with ``make_train_eval_datasets``: EgoAVFlow's gets the
    in-memory view, another policy's is LeRobot's own."""

    def cfg(policy):
        return TrainPipelineConfig(
            dataset=DatasetConfig(repo_id="egoavflow/policy-test", root=str(policy_root)), policy=policy
        )

    train, _ = lerobot_factory.make_train_eval_datasets(cfg(EgoAVFlowConfig(preset="small", device="cpu")))
    assert isinstance(train, FrameCache) and len(train) == 24
    other, _ = lerobot_factory.make_train_eval_datasets(cfg(DiffusionConfig(device="cpu")))
    assert type(other) is LeRobotDataset


def test_dataset_hooks_run_in_order_and_are_not_stacked(policy_root, monkeypatch):
    monkeypatch.setattr(lerobot_compat, "_dataset_hooks", {})  # the policy's hook is back after the test
    seen = []

    def first(cfg, dataset):
        seen.append("first")
        return dataset

    def second(cfg, dataset):
        seen.append("second")
        return ("wrapped", dataset)

    wrapper = lerobot_factory.make_dataset
    assert wrapper.__wrapped__ is lerobot_compat._make_dataset_original  # LeRobot's, wrapped once
    lerobot_compat.add_training_dataset_hook(first)
    lerobot_compat.add_training_dataset_hook(second)
    lerobot_compat.add_training_dataset_hook(first)  # the same hook again (as from a reloaded module)
    assert lerobot_factory.make_dataset is wrapper
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="egoavflow/policy-test", root=str(policy_root)),
        policy=DiffusionConfig(device="cpu"),
    )
    result = lerobot_factory.make_dataset(cfg)
    assert seen == ["first", "second"]
    assert result[0] == "wrapped" and isinstance(result[1], LeRobotDataset)


# ------------------------------------------------------------------------ streaming video encoder


def test_the_streaming_encoder_drops_no_frame_when_waited_for(tmp_path):
    features = {
        "observation.image": {
            "dtype": "video",
            "shape": (64, 64, 3),
            "names": ["height", "width", "channels"],
        }
    }
    dataset = LeRobotDataset.create(
        "test/compat-video",
        10,
        features,
        root=tmp_path / "video",
        use_videos=True,
        streaming_encoding=True,
        encoder_queue_maxsize=1,
    )
    rng = np.random.default_rng(0)
    n = 15
    for _ in range(n):
        lerobot_compat.wait_for_streaming_encoder(dataset)
        dataset.add_frame(
            {"observation.image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "task": "t"}
        )
    assert lerobot_compat.dropped_video_frames(dataset) == 0
    dataset.save_episode()
    dataset.finalize()
    read = LeRobotDataset("test/compat-video", root=tmp_path / "video")
    assert read.num_frames == n and read[n - 1]["observation.image"].shape == (3, 64, 64)
    # A dataset that is only read has no encoder: nothing to wait for, nothing dropped.
    lerobot_compat.wait_for_streaming_encoder(read)
    assert lerobot_compat.dropped_video_frames(read) == 0


# ------------------------------------------------------------------------------- image embedding


def test_image_embedding_is_skipped_only_for_tables_without_images():
    original = lerobot_io_utils.embed_images
    arrays = datasets.Dataset.from_dict({"a": [[1.0, 2.0], [3.0, 4.0]]})
    images = datasets.Dataset.from_dict(
        {"img": [Image.new("RGB", (4, 4), (10, 20, 30))]},
        features=datasets.Features({"img": datasets.Image()}),
    )
    with lerobot_compat.skip_image_embedding_without_images():
        assert lerobot_io_utils.embed_images(arrays) is arrays
        assert lerobot_dataset_writer.embed_images(arrays) is arrays  # LeRobot's writer imports it by name
        embedded = lerobot_io_utils.embed_images(images)
        assert embedded is not images and embedded[0]["img"].getpixel((0, 0)) == (10, 20, 30)
    assert lerobot_io_utils.embed_images is original and lerobot_dataset_writer.embed_images is original


# --------------------------------------------------------------------- typed parquet in aggregation


def test_aggregation_writes_two_dimensional_features_typed(tmp_path):
    features = {
        "observation.flow": {"dtype": "float32", "shape": (3, 4), "names": None},
        "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    }
    flow = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    df = pd.DataFrame({"observation.flow": list(flow), "episode_index": [0, 1]})
    # LeRobot's own writer cannot infer the nested type (the reason for this touch).
    with pytest.raises((pyarrow.ArrowTypeError, pyarrow.ArrowInvalid)):
        lerobot_aggregate.to_parquet_one_row_group_per_episode(df, tmp_path / "untyped.parquet")
    original = lerobot_aggregate.to_parquet_one_row_group_per_episode
    with lerobot_compat.typed_parquet_in_aggregation(features):
        lerobot_aggregate.to_parquet_one_row_group_per_episode(df, tmp_path / "typed.parquet")
        other = pd.DataFrame({"episode_index": [0, 0, 1]})  # other columns: LeRobot's writer
        lerobot_aggregate.to_parquet_one_row_group_per_episode(other, tmp_path / "other.parquet")
    assert lerobot_aggregate.to_parquet_one_row_group_per_episode is original
    table = pq.read_table(tmp_path / "typed.parquet")
    np.testing.assert_array_equal(
        np.array(table.column("observation.flow").to_pylist(), dtype=np.float32), flow
    )
    assert pq.ParquetFile(tmp_path / "typed.parquet").num_row_groups == 2  # one per episode
    assert pq.ParquetFile(tmp_path / "other.parquet").num_row_groups == 2


# ------------------------------------------------------------------------- lerobot-train's output


def test_absent_config_keys_load_with_their_registered_value(tmp_path):
    """A saved config.json lacking a registered key loads with the registered value, one that has it
    (or a caller's override) keeps its own, and another policy type is left alone."""
    import json

    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

    EgoAVFlowConfig(gripper_frame_offset_m=0.03).save_pretrained(tmp_path / "new")
    saved = json.loads((tmp_path / "new" / "config.json").read_text())
    assert PreTrainedConfig.from_pretrained(tmp_path / "new").gripper_frame_offset_m == 0.03
    del saved["gripper_frame_offset_m"]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.json").write_text(json.dumps(saved))
    assert PreTrainedConfig.from_pretrained(tmp_path / "old").gripper_frame_offset_m == 0.0
    overridden = PreTrainedConfig.from_pretrained(
        tmp_path / "old", cli_overrides=["--gripper_frame_offset_m=0.02"]
    )
    assert overridden.gripper_frame_offset_m == 0.02
    lerobot_compat.set_absent_key_defaults("diffusion", {"n_obs_steps": 5})
    try:
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

        DiffusionConfig().save_pretrained(tmp_path / "diffusion")
        assert (
            PreTrainedConfig.from_pretrained(tmp_path / "diffusion").n_obs_steps
            == DiffusionConfig().n_obs_steps
        )
        d = json.loads((tmp_path / "diffusion" / "config.json").read_text())
        del d["n_obs_steps"]
        (tmp_path / "diffusion" / "config.json").write_text(json.dumps(d))
        assert PreTrainedConfig.from_pretrained(tmp_path / "diffusion").n_obs_steps == 5
    finally:
        del lerobot_compat._absent_key_defaults["diffusion"]


def test_checkpoint_layout_matches_lerobot_train(tmp_path):
    from lerobot.common.train_utils import get_step_checkpoint_dir, save_training_step, update_last_checkpoint
    from lerobot.utils.constants import TRAINING_STATE_DIR

    out = tmp_path / "train"
    assert lerobot_compat.pretrained_model_dir(out) == out / "checkpoints" / "last" / "pretrained_model"
    assert lerobot_compat.last_training_step(out) == 0
    for step in (2, 4):  # as lerobot-train saves checkpoints
        checkpoint = get_step_checkpoint_dir(out, 4, step)
        (checkpoint / TRAINING_STATE_DIR).mkdir(parents=True)
        save_training_step(step, checkpoint / TRAINING_STATE_DIR)
        update_last_checkpoint(checkpoint)
    assert lerobot_compat.last_training_step(out) == 4
    assert lerobot_compat.pretrained_model_dir(out).resolve().parent == get_step_checkpoint_dir(out, 4, 4)


# ------------------------------------------------------------------------------ nothing elsewhere


@functools.cache
def _lerobot_private_names() -> frozenset[str]:
    """Private attribute, function and class names LeRobot defines (``self._x = ...``, ``def _x``)."""
    return frozenset(_private_names(Path(lerobot.__file__).parent.rglob("*.py")))


# ``self._x = ...`` / ``self._x: T = ...`` and ``def _x`` / ``class _x`` (a regex: parsing all of LeRobot
# with ``ast`` takes seconds).
_DEFINES_PRIVATE = re.compile(
    r"\.(_[A-Za-z]\w*)\s*(?::[^=\n]+)?=(?!=)|^\s*(?:async\s+)?(?:def|class)\s+(_[A-Za-z]\w*)", re.M
)


def _private_names(files) -> set[str]:
    """Private attribute, function and class names defined in ``files`` (dunders aside)."""
    names = set()
    for path in files:
        for attr, definition in _DEFINES_PRIVATE.findall(path.read_text()):
            name = attr or definition
            if not name.endswith("__"):
                names.add(name)
    return names


def _source_files() -> list[Path]:
    files = [p for d in SOURCE_DIRS for p in (REPO / d).rglob("*.py")]
    return sorted(p for p in files + [REPO / f for f in SOURCE_FILES] if p != COMPAT)


def _lerobot_module_aliases(tree: ast.AST) -> set[str]:
    """Names bound to a LeRobot module or object (``import lerobot.x as m``, ``from lerobot import m``)."""
    aliases = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "lerobot" or a.name.startswith("lerobot."):
                    aliases.add(a.asname or a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "lerobot":
            aliases.update(a.asname or a.name for a in node.names)
    return aliases


def lerobot_internal_uses(
    path: Path, lerobot_private: frozenset[str], own_private: set[str], root: Path = REPO
) -> list[str]:
    """``path:line: code`` for each private access into LeRobot and each LeRobot attribute replaced.

    A private access is ``x._name`` or ``getattr(x, "_name")`` where LeRobot defines ``_name`` and this
    project does not (so ``self._queues`` of our own policy is not one), or an import of a private
    name from ``lerobot``.
    """
    tree = ast.parse(path.read_text(), str(path))
    foreign = lerobot_private - own_private
    aliases = _lerobot_module_aliases(tree)
    found = []

    def hit(node: ast.AST) -> None:
        found.append(f"{path.relative_to(root)}:{node.lineno}: {ast.unparse(node)}")

    def rooted_in_lerobot(node: ast.AST) -> bool:
        while isinstance(node, ast.Attribute):
            node = node.value
        return isinstance(node, ast.Name) and node.id in aliases

    def is_use(node: ast.AST) -> bool:
        if isinstance(node, ast.Attribute):
            private = node.attr in foreign and not (
                isinstance(node.value, ast.Name) and node.value.id in OWNERS
            )
            replaced = isinstance(node.ctx, ast.Store | ast.Del) and rooted_in_lerobot(node.value)
            return private or replaced
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.args[1:]:
            name, func = node.args[1], node.func.id
            if not isinstance(name, ast.Constant) or func not in ("getattr", "hasattr", "setattr", "delattr"):
                return False
            return name.value in foreign or (
                func in ("setattr", "delattr") and rooted_in_lerobot(node.args[0])
            )
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "lerobot":
            return any(a.name.startswith("_") for a in node.names)
        return False

    for node in ast.walk(tree):
        if is_use(node):
            hit(node)
    return found


def test_no_lerobot_internal_is_used_outside_the_compat_module():
    lerobot_private = _lerobot_private_names()
    own_private = _private_names(_source_files())
    found = [
        use for path in _source_files() for use in lerobot_internal_uses(path, lerobot_private, own_private)
    ]
    assert not found, "use LeRobot internals only through lerobot_egoavflow/lerobot_compat.py:\n" + "\n".join(
        found
    )


def test_the_internal_use_finder_finds_each_kind(tmp_path):
    """The finder itself: each kind of touch in a file is reported, our own private names are not."""
    lerobot_private = _lerobot_private_names()
    sample = tmp_path / "sample.py"
    sample.write_text(
        "import lerobot.datasets.factory as factory\n"
        "from lerobot.datasets import io_utils\n"
        "from lerobot.datasets.video_utils import _get_codec_options\n"
        "factory.make_dataset = None\n"
        "setattr(io_utils, 'embed_images', None)\n"
        "queues = dataset.writer._streaming_encoder._frame_queues\n"
        "reader = getattr(dataset, '_ensure_reader')\n"
        "ours = policy._own_cache\n"
        "def f(self):\n"
        "    return self._streaming_encoder\n"
    )
    uses = lerobot_internal_uses(sample, lerobot_private, {"_own_cache"}, root=tmp_path)
    lines = sorted({int(u.split(":")[1]) for u in uses})
    assert lines == [3, 4, 5, 6, 7], uses
