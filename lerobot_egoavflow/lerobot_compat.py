"""Every use of LeRobot internals, in one place.

The plugin is written against LeRobot 0.6.1 (``LEROBOT_VERSION``). Where LeRobot's public API does
not reach, this module is the only code that touches its internals (private attributes, module
attributes replaced for a while). Each touch below says what it relies on and which public API
would replace it. Importing this module checks that every such internal still exists: a LeRobot
without one fails here with :class:`LeRobotCompatError`, naming the installed and the tested
version, instead of the touch silently doing nothing. ``tests/test_lerobot_compat.py`` tests each
touch, and a test there fails on a private access into LeRobot anywhere else in the source tree.

The checkpoint layout helpers at the end use LeRobot's public constants only; they live here so
that every piece of code that knows how ``lerobot-train`` lays out its output is in one module.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.metadata
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import lerobot.configs as lerobot_configs
import lerobot.datasets.aggregate as lerobot_aggregate
import lerobot.datasets.dataset_writer as lerobot_dataset_writer
import lerobot.datasets.factory as lerobot_factory
import lerobot.datasets.io_utils as lerobot_io_utils
import lerobot.datasets.video_utils as lerobot_video_utils
from lerobot.utils.constants import (
    CHECKPOINTS_DIR,
    LAST_CHECKPOINT_LINK,
    PRETRAINED_MODEL_DIR,
    TRAINING_STATE_DIR,
    TRAINING_STEP,
)

LEROBOT_VERSION = "0.6.1"  # the LeRobot release the touches below were written against and tested with


class LeRobotCompatError(ImportError):
    """The installed LeRobot lacks an internal this plugin relies on."""


def _fail(what: str, replacement: str) -> None:
    try:
        installed = importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        installed = "unknown"
    raise LeRobotCompatError(
        f"LeRobot {installed} lacks {what}, which lerobot_egoavflow relies on (written against LeRobot "
        f"{LEROBOT_VERSION}): update lerobot_egoavflow/lerobot_compat.py ({replacement})"
    )


def _names_in(func: Any) -> tuple[str, ...]:
    """The global and attribute names ``func``'s code refers to (``co_names``); () if not a function."""
    code = getattr(func, "__code__", None)
    return code.co_names if code is not None else ()


# ---------------------------------------------------------------------------- training dataset hook
#
# LeRobot 0.6.1: ``lerobot-train`` builds its dataset through ``factory.make_train_eval_datasets``,
# which calls the module global ``factory.make_dataset``; replacing that global is the only way in.
# Public API that would replace it: a dataset hook of the policy config, or a way to leave features
# out in ``DatasetConfig`` (neither exists in 0.6.1).

_dataset_hooks: dict[str, Callable[[Any, Any], Any]] = {}  # by the hook's qualified name, in order
_make_dataset_original: Callable[[Any], Any] | None = None


def _check_make_dataset() -> None:
    if not callable(getattr(lerobot_factory, "make_dataset", None)):
        _fail("lerobot.datasets.factory.make_dataset", "a dataset hook for lerobot-train")
    if "make_dataset" not in _names_in(getattr(lerobot_factory, "make_train_eval_datasets", None)):
        _fail(
            "lerobot.datasets.factory.make_train_eval_datasets calling the module's make_dataset",
            "a dataset hook for lerobot-train",
        )


def add_training_dataset_hook(hook: Callable[[Any, Any], Any]) -> None:
    """Pass every dataset LeRobot's ``make_dataset(cfg)`` builds through ``hook(cfg, dataset)``.

    Hooks run in the order added; adding a hook of the same qualified name again replaces it (a
    reloaded module does not stack a second copy). LeRobot's function is wrapped once, on the first
    call.
    """
    global _make_dataset_original
    _dataset_hooks[f"{hook.__module__}.{hook.__qualname__}"] = hook
    if _make_dataset_original is None:
        _make_dataset_original = lerobot_factory.make_dataset
        functools.update_wrapper(_make_dataset_with_hooks, _make_dataset_original)
        lerobot_factory.make_dataset = _make_dataset_with_hooks


def _make_dataset_with_hooks(cfg: Any) -> Any:
    dataset = _make_dataset_original(cfg)
    for hook in list(_dataset_hooks.values()):
        dataset = hook(cfg, dataset)
    return dataset


# ------------------------------------------------------------------------ streaming video encoder
#
# LeRobot 0.6.1: ``DatasetWriter._streaming_encoder`` (a ``StreamingVideoEncoder``) drops a frame
# when its per-camera queue (``_frame_queues``) stays full for 0.1 s, and counts the drops in
# ``_dropped_frames``: right for live recording, wrong for an offline conversion, which must wait.
# Public API that would replace it: a blocking ``feed_frame`` (or ``drop_frames=False``) option and a
# public drop count on the writer.


def _check_streaming_encoder() -> None:
    writer_init = _names_in(lerobot_dataset_writer.DatasetWriter.__init__)
    if "_streaming_encoder" not in writer_init:
        _fail("DatasetWriter._streaming_encoder", "a blocking feed_frame option of the streaming encoder")
    encoder_init = _names_in(lerobot_video_utils.StreamingVideoEncoder.__init__)
    for name in ("_frame_queues", "_dropped_frames"):
        if name not in encoder_init:
            _fail(f"StreamingVideoEncoder.{name}", "a blocking feed_frame option and a public drop count")


def _streaming_encoder(dataset: Any) -> Any:
    writer = dataset.writer
    return writer._streaming_encoder if writer is not None else None


def wait_for_streaming_encoder(dataset: Any, poll_s: float = 0.001) -> None:
    """Block while a camera queue of ``dataset``'s streaming encoder is full (the next frame would
    otherwise be dropped after 0.1 s). No-op for a dataset without streaming encoding."""
    encoder = _streaming_encoder(dataset)
    if encoder is None:
        return
    for frame_queue in list(encoder._frame_queues.values()):
        while frame_queue.full():
            time.sleep(poll_s)


def dropped_video_frames(dataset: Any) -> int:
    """Frames the streaming encoder of ``dataset`` dropped in the current episode (0 without one)."""
    encoder = _streaming_encoder(dataset)
    return int(sum(encoder._dropped_frames.values())) if encoder is not None else 0


# ------------------------------------------------------------------------------- image embedding
#
# LeRobot 0.6.1 runs ``io_utils.embed_images`` (a row-by-row ``datasets.map``) on every episode table
# it saves (``dataset_writer.embed_images``, imported by name) and every data file it merges
# (``io_utils.to_parquet_with_hf_images``), whatever the features; for tables with no image feature
# it changes nothing but costs about 1 ms per frame. Public API that would replace it: LeRobot
# skipping the pass when no feature needs embedding.


def _check_embed_images() -> None:
    original = getattr(lerobot_io_utils, "embed_images", None)
    if not callable(original):
        _fail("lerobot.datasets.io_utils.embed_images", "LeRobot skipping image embedding itself")
    if getattr(lerobot_dataset_writer, "embed_images", None) is not original:
        _fail("lerobot.datasets.dataset_writer.embed_images (io_utils' function)", "as above")
    if "embed_images" not in _names_in(lerobot_dataset_writer.DatasetWriter._save_episode_data):
        _fail("DatasetWriter._save_episode_data calling embed_images", "as above")
    if "embed_images" not in _names_in(getattr(lerobot_io_utils, "to_parquet_with_hf_images", None)):
        _fail("io_utils.to_parquet_with_hf_images calling embed_images", "as above")


@contextlib.contextmanager
def skip_image_embedding_without_images() -> Iterator[None]:
    """Within this context LeRobot embeds images only into tables that have an image feature."""
    from datasets.features.features import require_storage_embed

    original = lerobot_io_utils.embed_images

    def embed_images(dataset):
        if any(require_storage_embed(f) for f in dataset.features.values()):
            return original(dataset)
        return dataset

    modules = [m for m in (lerobot_io_utils, lerobot_dataset_writer) if m.embed_images is original]
    for m in modules:
        m.embed_images = embed_images
    try:
        yield
    finally:
        for m in modules:
            m.embed_images = original


# --------------------------------------------------------------------- typed parquet in aggregation
#
# LeRobot 0.6.1's ``aggregate_datasets`` rebuilds data files from pandas with
# ``aggregate.to_parquet_one_row_group_per_episode`` (``pa.Table.from_pandas`` without a schema),
# which cannot infer nested 2-D arrays such as ``observation.flow (N, 4)`` (ArrowTypeError). Public
# API that would replace it: aggregation writing data files typed by the dataset features (as it
# already does for image datasets with ``to_parquet_with_hf_images``).


def _check_aggregate_parquet_writer() -> None:
    for name in ("to_parquet_one_row_group_per_episode", "to_parquet_with_hf_images"):
        if not callable(getattr(lerobot_aggregate, name, None)):
            _fail(f"lerobot.datasets.aggregate.{name}", "aggregation typed by the dataset features")
    if "to_parquet_one_row_group_per_episode" not in _names_in(
        getattr(lerobot_aggregate, "append_or_create_parquet_file", None)
    ):
        _fail(
            "aggregate.append_or_create_parquet_file calling to_parquet_one_row_group_per_episode",
            "aggregation typed by the dataset features",
        )


@contextlib.contextmanager
def typed_parquet_in_aggregation(features: dict[str, dict[str, Any]]) -> Iterator[None]:
    """Within this context ``aggregate_datasets`` writes data files holding exactly ``features``' columns
    with LeRobot's typed writer (``to_parquet_with_hf_images``), so 2-D array features survive."""
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    hf_features = get_hf_features_from_features(features)
    original = lerobot_aggregate.to_parquet_one_row_group_per_episode

    def to_parquet(df, path) -> None:
        if set(df.columns) != set(hf_features):
            return original(df, path)
        lerobot_aggregate.to_parquet_with_hf_images(df, path, features=hf_features)

    lerobot_aggregate.to_parquet_one_row_group_per_episode = to_parquet
    try:
        yield
    finally:
        lerobot_aggregate.to_parquet_one_row_group_per_episode = original


# ------------------------------------------------------------- defaults for keys absent from a config
#
# LeRobot 0.6.1: ``PreTrainedConfig.from_pretrained`` reads config.json and parses it with draccus,
# which fills an absent key from the dataclass default, with ``policy_kwargs["cli_overrides"]`` as the
# command line; a field added later thus loads an old checkpoint with the new default. Wrapping the
# classmethod to put a default for each absent key first on that command line (a caller's own override
# comes later and wins) is the only way to tell an absent key from a fresh config. Public API that would
# replace it: a config version or an upgrade hook of ``PreTrainedConfig``.

_absent_key_defaults: dict[str, dict[str, Any]] = {}  # by policy type: key -> value for old files


def _check_config_from_pretrained() -> None:
    func = getattr(getattr(lerobot_configs.PreTrainedConfig, "from_pretrained", None), "__func__", None)
    if func is None or "cli_overrides" not in func.__code__.co_consts:
        _fail(
            "PreTrainedConfig.from_pretrained reading policy_kwargs['cli_overrides']",
            "defaults for keys absent from a saved config",
        )


def _saved_config(pretrained_name_or_path: Any, kwargs: dict[str, Any]) -> dict[str, Any] | None:
    """The config.json ``from_pretrained`` will read (a local directory or the Hub's cached file), or None
    where it cannot be read here (``from_pretrained`` then reports why)."""
    import json

    from huggingface_hub import hf_hub_download
    from huggingface_hub.constants import CONFIG_NAME

    path = Path(str(pretrained_name_or_path))
    try:
        if path.is_dir():
            config_file = path / CONFIG_NAME
        else:
            names = ("force_download", "proxies", "token", "cache_dir", "local_files_only", "revision")
            config_file = hf_hub_download(
                repo_id=str(pretrained_name_or_path),
                filename=CONFIG_NAME,
                **{k: kwargs[k] for k in names if k in kwargs},
            )
        saved = json.loads(Path(config_file).read_text())
    except Exception:  # from_pretrained raises the error of record for the same file
        return None
    return saved if isinstance(saved, dict) else None


def set_absent_key_defaults(policy_type: str, defaults: dict[str, Any]) -> None:
    """Load a saved ``policy_type`` config.json lacking one of ``defaults``' keys with that value.

    LeRobot's classmethod is wrapped once, on the first call; a config built in code or on the command
    line keeps its dataclass defaults.
    """
    _absent_key_defaults[policy_type] = dict(defaults)
    if getattr(lerobot_configs.PreTrainedConfig.from_pretrained, "_egoavflow_wrapped", False):
        return
    original = lerobot_configs.PreTrainedConfig.from_pretrained.__func__

    def from_pretrained(cls: type, pretrained_name_or_path: Any, **kwargs: Any) -> Any:
        saved = _saved_config(pretrained_name_or_path, kwargs)
        if saved is not None and saved.get("type") in _absent_key_defaults:
            absent = _absent_key_defaults[saved["type"]].items()
            first = [f"--{key}={value}" for key, value in absent if key not in saved]
            kwargs["cli_overrides"] = [*first, *kwargs.get("cli_overrides", [])]
        return original(cls, pretrained_name_or_path, **kwargs)

    functools.update_wrapper(from_pretrained, original)
    from_pretrained._egoavflow_wrapped = True  # type: ignore[attr-defined]
    lerobot_configs.PreTrainedConfig.from_pretrained = classmethod(from_pretrained)


# ------------------------------------------------------------------------- lerobot-train's output
#
# Public: LeRobot's constants (``lerobot.utils.constants``) and ``load_training_step``.


def last_checkpoint_dir(train_output_dir: str | Path) -> Path:
    """``<output_dir>/checkpoints/last``: the link ``lerobot-train`` points at its newest checkpoint."""
    return Path(train_output_dir) / CHECKPOINTS_DIR / LAST_CHECKPOINT_LINK


def pretrained_model_dir(train_output_dir: str | Path) -> Path:
    """``<output_dir>/checkpoints/last/pretrained_model``: the newest policy, for ``--policy.path``."""
    return last_checkpoint_dir(train_output_dir) / PRETRAINED_MODEL_DIR


def last_training_step(train_output_dir: str | Path) -> int:
    """The optimizer step of the newest checkpoint of a ``lerobot-train`` run; 0 before the first."""
    state = last_checkpoint_dir(train_output_dir) / TRAINING_STATE_DIR
    if not (state / TRAINING_STEP).is_file():
        return 0
    from lerobot.common.train_utils import load_training_step

    return int(load_training_step(state))


CHECKS: tuple[Callable[[], None], ...] = (
    _check_make_dataset,
    _check_streaming_encoder,
    _check_embed_images,
    _check_aggregate_parquet_writer,
    _check_config_from_pretrained,
)
for _check in CHECKS:
    _check()
