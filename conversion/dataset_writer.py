"""Writing converted episodes as a LeRobotDataset v3, safely and in parallel.

Design (the datatrove porting pattern of LeRobot, one dataset per shard, then ``aggregate_datasets``):

* Each raw episode is converted (:func:`~lerobot_egoavflow.conversion.convert.convert_episode`) and
  written as its own one-episode LeRobotDataset (``create`` / ``add_frame`` / ``save_episode`` /
  ``finalize``) in a staging folder next to the output, ``.<name>.partial/episodes/<episode>``. It is
  written under a temporary name and renamed only after ``finalize()`` and a check that every video
  has all its frames, so a finished shard is always complete. ``--workers K`` runs K such jobs in
  separate processes. One worker overlaps two episodes: while LeRobot's writer encodes episode k, a
  background thread reads and converts episode k+1 (a prefetch of one episode, so at most two
  episodes are in memory).
* When every episode is done, the shards are merged in the raw folder's (sorted) order with
  ``lerobot.datasets.aggregate.aggregate_datasets``, the merged dataset is loaded back and checked,
  the quality report is added, and only then is it moved to the output folder. An interrupted run
  leaves the output folder untouched (absent, or the previous complete dataset).
* ``--resume`` keeps the finished shards (and, when the output already exists, the episodes in it) and
  converts only the rest; nothing is converted twice.
* The dataset's shape (fps, image size, number of query points) is the majority of all episodes (or
  set explicitly); episodes that differ are skipped and named before any conversion work.
* Process hygiene: a lock next to the output (``.<name>.lock``) keeps a second conversion from writing
  the same root; workers end with the converter however it ends (SIGKILL included: they watch its
  process, and the fork server's death); SIGINT and SIGTERM stop the workers, remove their unfinished
  shards and raise :class:`ConversionInterrupted`, whose message says what is complete.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import multiprocessing
import os
import select
import shutil
import signal
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from lerobot_egoavflow import features as feat

from .convert import ConversionOptions, ConvertedEpisode, convert_episode
from .dataset_camera import write_episode_cameras
from .quality import EpisodeQuality, read_report, write_report
from .raw_format import (
    BoardSpec,
    RawFormatError,
    broken_episode_links,
    list_episode_dirs,
    probe_raw_episode,
    read_board,
)

logger = logging.getLogger(__name__)

SHARD_QUALITY_FILE = "meta/egoavflow_episode.json"
STAGING_STATE_FILE = "conversion.json"
ROBOT_TYPE = "egocentric_human"


class ConversionError(RuntimeError):
    """The conversion as a whole cannot proceed (output exists, incompatible resume, nothing to convert)."""


class ConversionInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the conversion; the finished episodes are kept for ``--resume``."""

    def __init__(self, signal_name: str, complete: int, total: int, staging: Path):
        self.signal_name = signal_name
        self.complete = complete
        self.total = total
        super().__init__(
            f"interrupted by {signal_name}: {complete} of {total} episodes are converted and kept in "
            f"{staging}; run the same command with --resume to convert the rest"
        )


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt."""


@dataclass
class WriterOptions:
    video: bool = True  # store the colour frames as the video feature observation.images.ego
    depth: bool = False  # store the depth frames as the depth-map video observation.images.depth
    vcodec: str = "libsvtav1"  # RGB codec (LeRobot's RGBEncoderConfig); "h264" encodes faster
    crf: int | None = None  # RGB quality (None = LeRobot's default for the codec)
    encoder_threads: int | None = None  # encoder threads per worker (None = the codec decides)
    robot_type: str = ROBOT_TYPE  # robot_type stored in info.json
    # The dataset's shape; None: the value most episodes have (the others are skipped and named).
    fps: int | None = None  # frames per second
    n_points: int | None = None  # query points N of observation.flow
    image_hw: tuple[int, int] | None = None  # (height, width) of the video features


@dataclass(frozen=True)
class DatasetSpec:
    """What every episode of one dataset must share."""

    fps: int
    image_hw: tuple[int, int]
    n_points: int

    def features(self, writer: WriterOptions) -> dict[str, dict[str, Any]]:
        return feat.dataset_features(self.n_points, self.image_hw, video=writer.video, depth=writer.depth)


@dataclass
class ConversionReport:
    repo_id: str
    root: Path
    episodes: list[EpisodeQuality] = field(default_factory=list)  # dataset episodes, in index order
    failures: dict[str, str] = field(default_factory=dict)  # skipped raw episodes and why
    converted_now: list[str] = field(default_factory=list)  # episodes converted by this run
    timings_s: dict[str, float] = field(default_factory=dict)  # summed per-stage seconds of this run
    frames_now: int = 0  # frames converted by this run
    wall_s: float = 0.0  # wall-clock seconds of this run
    written: bool = False  # a dataset exists at ``root`` (False when no episode could be converted)

    @property
    def ok(self) -> bool:
        return not self.failures


# ---------------------------------------------------------------------------------------------- one episode


def _encoders(writer: WriterOptions):
    from lerobot.configs import DepthEncoderConfig, RGBEncoderConfig

    rgb_kwargs: dict[str, Any] = {"vcodec": writer.vcodec}
    if writer.crf is not None:
        rgb_kwargs["crf"] = writer.crf
    # Still lossless HEVC 12-bit as LeRobot's default, but x265's fastest preset (about 3x faster) and
    # quiet; depth_min = 0 keeps "no measurement" (0) as 0 through LeRobot's log quantiser.
    depth = DepthEncoderConfig(
        depth_min=0.0, preset="ultrafast", extra_options={"x265-params": "lossless=1:log-level=error"}
    )
    return RGBEncoderConfig(**rgb_kwargs), depth


def _video_frame_counts(root: Path) -> dict[str, int]:
    import av

    counts = {}
    for path in sorted((root / "videos").rglob("*.mp4")):
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            n = stream.frames or sum(1 for _ in container.demux(stream) if _.size)
        counts[str(path.relative_to(root))] = int(n)
    return counts


def write_episode_dataset(
    episode: ConvertedEpisode,
    repo_id: str,
    root: str | Path,
    spec: DatasetSpec,
    writer: WriterOptions,
    on_frame: Callable[[], None] | None = None,
) -> None:
    """Write ``episode`` as a new one-episode LeRobotDataset at ``root``.

    Raises ``RuntimeError`` when a video lost frames (the folder is then incomplete: discard it).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egoavflow import lerobot_compat

    rgb_encoder, depth_encoder = _encoders(writer)
    dataset = LeRobotDataset.create(
        repo_id,
        spec.fps,
        spec.features(writer),
        root=root,
        robot_type=writer.robot_type,
        use_videos=True,
        rgb_encoder=rgb_encoder,
        depth_encoder=depth_encoder,
        streaming_encoding=True,
        encoder_threads=writer.encoder_threads,
    )
    try:
        for frame in episode.frames(video=writer.video, depth=writer.depth):
            # LeRobot's streaming encoder drops frames when its queue stays full for 0.1 s (right for
            # live recording); an offline conversion must never drop one, so it waits instead.
            lerobot_compat.wait_for_streaming_encoder(dataset)
            dataset.add_frame(frame)
            if on_frame is not None:
                on_frame()
        if dropped := lerobot_compat.dropped_video_frames(dataset):
            raise RuntimeError(f"the video encoder dropped {dropped} frames")
        with lerobot_compat.skip_image_embedding_without_images():
            dataset.save_episode()
    finally:
        dataset.finalize()
    for path, n in _video_frame_counts(Path(root)).items():
        if n != episode.num_frames:
            raise RuntimeError(f"{path} has {n} frames, the episode {episode.num_frames}")


def _check_spec(episode: ConvertedEpisode, spec: DatasetSpec, writer: WriterOptions) -> None:
    if round(episode.fps) != spec.fps:
        raise RawFormatError(
            episode.name, "meta.json", "fps", f"{episode.fps} differs from the dataset's {spec.fps}"
        )
    if episode.flow.shape[1] != spec.n_points:
        raise RawFormatError(
            episode.name,
            "cotracker",
            "tracks",
            f"{episode.flow.shape[1]} points, the dataset has {spec.n_points}",
        )
    if (writer.video or writer.depth) and episode.image_hw != spec.image_hw:
        raise RawFormatError(
            episode.name,
            "rgb",
            "size",
            f"{episode.image_hw[::-1]} differs from the dataset's {spec.image_hw[::-1]}",
        )


def prepare_episode(
    episode_dir: Path, board: BoardSpec, options: ConversionOptions, writer: WriterOptions, spec: DatasetSpec
) -> ConvertedEpisode:
    """Read and convert one episode, keeping the frames ``writer`` stores, and check it fits ``spec``."""
    opts = replace(options, keep_rgb=writer.video or writer.depth, keep_depth=writer.depth)
    episode = convert_episode(episode_dir, board, opts)
    _check_spec(episode, spec, writer)
    return episode


def write_shard(
    episode: ConvertedEpisode,
    shard_root: Path,
    writer: WriterOptions,
    spec: DatasetSpec,
    repo_id: str,
    on_frame: Callable[[], None] | None = None,
) -> tuple[EpisodeQuality, dict[str, float]]:
    """Write a converted episode as a finished shard at ``shard_root`` (atomically)."""
    tmp = shard_root.parent / f".tmp-{shard_root.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        timings = dict(episode.timings_s)
        start = (time.perf_counter(), time.process_time())
        write_episode_dataset(episode, repo_id, tmp, spec, writer, on_frame)
        timings["encoding"] = time.perf_counter() - start[0]
        timings["encoding_cpu"] = time.process_time() - start[1]
        (tmp / SHARD_QUALITY_FILE).write_text(json.dumps(episode.quality.to_dict(), indent=2) + "\n")
        os.replace(tmp, shard_root)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return episode.quality, timings


def convert_to_shard(
    episode_dir: Path,
    shard_root: Path,
    board: BoardSpec,
    options: ConversionOptions,
    writer: WriterOptions,
    spec: DatasetSpec,
    repo_id: str,
    on_frame: Callable[[], None] | None = None,
) -> tuple[EpisodeQuality, dict[str, float]]:
    """Convert one episode and write it as a finished shard at ``shard_root`` (atomically)."""
    episode = prepare_episode(episode_dir, board, options, writer, spec)
    return write_shard(episode, shard_root, writer, spec, repo_id, on_frame)


def _error_result(episode_dir: Path, error: Exception) -> dict[str, Any]:
    """One episode's error line: the RawFormatError itself, or a bug's type, message and traceback."""
    if isinstance(error, RawFormatError):
        return {"episode": episode_dir.name, "error": str(error)}
    tb = "".join(traceback.format_exception(error, limit=6))
    return {
        "episode": episode_dir.name,
        "error": f"episode '{episode_dir.name}': {type(error).__name__}: {error}\n{tb}",
    }


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with(pid: int) -> None:
    """End this worker (SIGKILL) as soon as the converter process ``pid`` ends, however it ends.

    A worker's parent is the fork server, not the converter: ``PR_SET_PDEATHSIG`` covers the fork
    server's death, and a thread blocked on a pidfd of the converter covers the converter's (a pidfd
    becomes readable when its process exits, and cannot be confused with a later process of that pid).
    The fork server itself notices the converter's death too, but its interpreter, with LeRobot
    loaded, takes seconds to exit; the worker that sees the converter gone ends it at once.
    """
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    server = os.getppid()
    try:
        pidfd = os.pidfd_open(pid)
    except ProcessLookupError:  # the converter is already gone
        os.kill(os.getpid(), signal.SIGKILL)
        return

    def watch() -> None:
        select.select([pidfd], [], [])
        if server not in (pid, 1) and os.getppid() == server:
            with contextlib.suppress(OSError):
                os.kill(server, signal.SIGKILL)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="egoavflow-converter-watch", daemon=True).start()


def _worker_init(converter_pid: int | None = None) -> None:
    import cv2
    import datasets
    import torch

    # Ctrl-C reaches the whole process group; the converter stops the workers itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if converter_pid is not None:
        _die_with(converter_pid)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    datasets.disable_progress_bars()
    logging.getLogger().setLevel(logging.WARNING)
    os.environ.setdefault("SVT_LOG", "1")


def worker_context() -> multiprocessing.context.BaseContext:
    """The ``--workers`` process context: a fork server that has imported LeRobot once forks them.

    So no worker imports LeRobot again (~5 s each) and this possibly multi-threaded process is never
    forked. The server starts with the first pool of a process and serves every later one.
    """
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(
        ["lerobot_egoavflow.conversion.dataset_writer", "lerobot.datasets.lerobot_dataset"]
    )
    return ctx


def _shard_job(args: tuple) -> dict[str, Any]:
    """Process-pool entry: never raises, returns the quality or the error line."""
    episode_dir = args[0]
    try:
        quality, timings = convert_to_shard(*args)
        return {"episode": episode_dir.name, "quality": quality.to_dict(), "timings": timings}
    except Exception as e:  # a bad episode, a bug or an environment problem: keep the others going
        return _error_result(episode_dir, e)


def _prepare_job(job: tuple) -> ConvertedEpisode | dict[str, Any]:
    """Prefetch-thread entry: the converted episode, or its error result (never raises)."""
    episode_dir, _, board, options, writer, spec, _ = job
    try:
        return prepare_episode(episode_dir, board, options, writer, spec)
    except Exception as e:
        return _error_result(episode_dir, e)


def _write_job(job: tuple, episode: ConvertedEpisode, on_frame: Callable[[], None] | None) -> dict[str, Any]:
    episode_dir, shard_root, _, _, writer, spec, repo_id = job
    try:
        quality, timings = write_shard(episode, shard_root, writer, spec, repo_id, on_frame)
        return {"episode": episode_dir.name, "quality": quality.to_dict(), "timings": timings}
    except Exception as e:
        return _error_result(episode_dir, e)


def _run_in_this_process(
    jobs: list[tuple], prefetch: bool, on_frame: Callable[[], None], done: Callable[[tuple, dict], None]
) -> None:
    """Convert and write ``jobs`` in order; with ``prefetch`` episode k+1 is converted while k is written.

    The conversion of the next episode (decoding, board detection, flow) runs in one background
    thread; OpenCV, numpy and the video encoder release the GIL, so the two overlap on two cores.
    """
    if not prefetch:
        for job in jobs:
            result = _prepare_job(job)
            if isinstance(result, ConvertedEpisode):
                result = _write_job(job, result, on_frame)  # the episode's frames are dropped here
            done(job, result)
        return
    upcoming = _in_background(_prepare_job, jobs[0]) if jobs else None
    for i, job in enumerate(jobs):
        result = upcoming()
        upcoming = _in_background(_prepare_job, jobs[i + 1]) if i + 1 < len(jobs) else None
        if isinstance(result, ConvertedEpisode):
            result = _write_job(job, result, on_frame)
        done(job, result)


def _in_background(fn: Callable[..., Any], *args: Any) -> Callable[[], Any]:
    """Run ``fn(*args)`` (which never raises) in a daemon thread; returns a function that waits for it.

    A daemon thread, not an executor's: on an interrupt the process exits without waiting for the
    episode being prefetched (it is only read and converted, nothing of it is written).
    """
    box: list[Any] = []
    thread = threading.Thread(target=lambda: box.append(fn(*args)), name="egoavflow-prefetch", daemon=True)
    thread.start()

    def result() -> Any:
        thread.join()
        return box[0]

    return result


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Kill the pool's worker processes now, running jobs included.

    ``ProcessPoolExecutor.shutdown`` waits for running jobs (Python 3.14 adds ``kill_workers``); the
    processes are therefore taken from the executor's process table.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for p in processes:
        with contextlib.suppress(Exception):
            p.kill()
    for p in processes:
        with contextlib.suppress(Exception):
            p.join(5)
    pool.shutdown(wait=False, cancel_futures=True)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """Within the main thread, SIGTERM raises :class:`_Terminated` (a KeyboardInterrupt) like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# ---------------------------------------------------------------------------------------------- a raw folder


@dataclass(frozen=True)
class _Probe:
    """What one episode says about the dataset's shape (meta.json and the tracks, no images)."""

    fps: int
    image_hw: tuple[int, int]
    n_points: int


def _probe_all(episode_dirs: list[Path]) -> tuple[dict[str, _Probe], dict[str, int]]:
    """The shape of every episode whose meta.json and tracks read, and frame counts (for progress)."""
    probes, counts = {}, {}
    for d in episode_dirs:
        counts[d.name] = len(list((d / "depth").glob("*.png"))) if (d / "depth").is_dir() else 0
        try:
            fps, cam, n_points = probe_raw_episode(d)
        except RawFormatError:
            continue  # its conversion reports why
        probes[d.name] = _Probe(round(fps), (cam.height, cam.width), n_points)
    return probes, counts


_SPEC_FLAGS = {"fps": "--fps", "image_hw": "--image-size", "n_points": "--n-points"}


def _majority(probes: dict[str, _Probe], key: str, given: Any) -> Any:
    """The value of ``key`` most episodes have (or ``given``); a tie is refused, naming the flag."""
    if given is not None:
        return given
    ranked = Counter(getattr(p, key) for p in probes.values()).most_common()
    if len(ranked) > 1 and ranked[0][1] == ranked[1][1]:
        values = ", ".join(f"{n} episodes with {v}" for v, n in ranked)
        flag = _SPEC_FLAGS[key]
        raise ConversionError(f"no majority for the dataset's {key} ({values}); set it with {flag}")
    return ranked[0][0]


def _choose_spec(probes: dict[str, _Probe], writer: WriterOptions) -> DatasetSpec | None:
    """The dataset's shape from all episodes: the majority of each of fps, image size and N."""
    if not probes:
        return None
    hw = writer.image_hw
    return DatasetSpec(
        fps=_majority(probes, "fps", writer.fps),
        image_hw=_majority(probes, "image_hw", tuple(hw) if hw is not None else None),
        n_points=_majority(probes, "n_points", writer.n_points),
    )


def _spec_outliers(
    probes: dict[str, _Probe], spec: DatasetSpec, writer: WriterOptions, names: list[str]
) -> dict[str, RawFormatError]:
    """The episodes among ``names`` whose shape differs from ``spec``, each with its error."""
    out = {}
    votes = len(probes)

    def share(key: str, value: Any) -> str:
        if getattr(writer, key) is not None:
            return f"set by {_SPEC_FLAGS[key]}"
        n = sum(getattr(p, key) == value for p in probes.values())
        return f"{n} of {votes} episodes; {_SPEC_FLAGS[key]} sets it"

    for name in names:
        p = probes.get(name)
        if p is None:
            continue
        if p.fps != spec.fps:
            out[name] = RawFormatError(
                name, "meta.json", "fps", f"{p.fps}, the dataset has {spec.fps} ({share('fps', spec.fps)})"
            )
        elif p.n_points != spec.n_points:
            out[name] = RawFormatError(
                name,
                "cotracker",
                "tracks",
                f"{p.n_points} query points, the dataset has {spec.n_points} "
                f"({share('n_points', spec.n_points)})",
            )
        elif (writer.video or writer.depth) and p.image_hw != tuple(spec.image_hw):
            (h, w), (sh, sw) = p.image_hw, spec.image_hw
            out[name] = RawFormatError(
                name,
                "meta.json",
                "camera",
                f"image size {w}x{h}, the dataset has {sw}x{sh} ({share('image_hw', tuple(spec.image_hw))})",
            )
    return out


def staged_spec(
    staging: Path, repo_id: str, options: ConversionOptions, writer: WriterOptions
) -> DatasetSpec | None:
    """The dataset shape an interrupted conversion in ``staging`` was started with (None: no such run);
    a run started with other options or flags is refused."""
    state_path = staging / STAGING_STATE_FILE
    if not state_path.is_file():
        return None
    saved = json.loads(state_path.read_text())
    spec = DatasetSpec(saved["spec"]["fps"], tuple(saved["spec"]["image_hw"]), saved["spec"]["n_points"])
    if saved != _state(repo_id, spec, options, writer):
        raise ConversionError(
            f"{staging} was started with other options or flags ({state_path}); "
            "rerun with the same ones, or delete it to start over"
        )
    return spec


def _staging_dir(root: Path) -> Path:
    return root.parent / f".{root.name}.partial"


def _is_complete_dataset(root: Path) -> bool:
    return (root / "meta" / "info.json").is_file() and read_report(root) is not None


def _state(
    repo_id: str, spec: DatasetSpec, options: ConversionOptions, writer: WriterOptions
) -> dict[str, Any]:
    """What decides the dataset's content (not how fast it is made): a resume must match it."""
    opts = {k: v for k, v in asdict(options).items() if k not in ("threads", "keep_rgb", "keep_depth")}
    state = {
        "repo_id": repo_id,
        "spec": asdict(spec),
        "writer": {k: v for k, v in asdict(writer).items() if k != "encoder_threads"},
        "options": opts,
    }
    return json.loads(json.dumps(state))  # tuples -> lists, as they are read back


@contextlib.contextmanager
def _quiet_writer_output():
    """LeRobot's writer shows a ``datasets`` "Map" bar per episode and SVT-AV1 a banner per video:
    off while converting (the converter has its own progress bars), restored afterwards."""
    import datasets

    os.environ.setdefault("SVT_LOG", "1")
    bars = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if bars:
            datasets.enable_progress_bars()


def _output_root(root: Path) -> Path:
    """``root`` checked to be usable as the output folder (its parent is created)."""
    for p in (root, *root.parents):
        if p.exists() and not p.is_dir():
            what = "--root" if p == root else f"--root's parent {p}"
            raise ConversionError(f"{what} is a file, not a folder: choose a folder for the dataset")
        if p.exists():
            break
    root.parent.mkdir(parents=True, exist_ok=True)
    return root


@contextlib.contextmanager
def _output_lock(root: Path):
    """Hold ``.<name>.lock`` next to ``root`` so that no second conversion writes the same dataset."""
    from filelock import FileLock, Timeout

    path = root.parent / f".{root.name}.lock"
    lock = FileLock(path)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise ConversionError(
            f"another egoavflow-convert is writing {root} (it holds {path}); wait for it to finish, "
            "or choose another --root"
        ) from None
    try:
        yield
    finally:
        lock.release()


def write_dataset(
    raw_dir: str | Path,
    repo_id: str,
    root: str | Path | None,
    options: ConversionOptions,
    writer: WriterOptions,
    workers: int = 1,
    resume: bool = False,
    push_to_hub: bool = False,
    private: bool | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    prefetch: bool = True,
) -> ConversionReport:
    """Convert ``raw_dir`` into the LeRobotDataset ``repo_id`` at ``root`` (see the module docstring).

    ``prefetch`` (one worker only): convert the next episode while the current one is encoded.

    Raises:
        ConversionError: the conversion as a whole cannot run (see the message).
        ConversionInterrupted: SIGINT or SIGTERM; the finished episodes are kept for ``resume``.
    """
    from lerobot.utils.constants import HF_LEROBOT_HOME

    root = _output_root(Path(root) if root is not None else HF_LEROBOT_HOME / repo_id)
    with _output_lock(root), _quiet_writer_output(), _sigterm_as_interrupt():
        return _write_dataset_locked(
            Path(raw_dir),
            repo_id,
            root,
            options,
            writer,
            workers,
            resume,
            push_to_hub,
            private,
            progress,
            log,
            prefetch,
        )


def _write_dataset_locked(
    raw: Path,
    repo_id: str,
    root: Path,
    options: ConversionOptions,
    writer: WriterOptions,
    workers: int,
    resume: bool,
    push_to_hub: bool,
    private: bool | None,
    progress: bool,
    log: Callable[[str], None] | None,
    prefetch: bool,
) -> ConversionReport:
    from tqdm.auto import tqdm

    say = log or (lambda msg: tqdm.write(msg))
    t_start = time.perf_counter()
    staging = _staging_dir(root)
    board = read_board(raw)
    episode_dirs = list_episode_dirs(raw)
    broken = broken_episode_links(raw)
    if not episode_dirs and not broken:
        raise ConversionError(f"{raw}: no episode folders found")

    existing: list[EpisodeQuality] = []
    probes, frame_counts = _probe_all(episode_dirs)
    spec = None
    if root.exists() and any(root.iterdir()):
        if not resume:
            raise ConversionError(
                f"{root} already exists; pass --resume to add new episodes, or choose another --root"
            )
        if not _is_complete_dataset(root):
            raise ConversionError(f"{root} exists but is not a dataset written by egoavflow-convert")
        previous = read_report(root)
        saved_spec = DatasetSpec(
            **{**previous["options"]["spec"], "image_hw": tuple(previous["options"]["spec"]["image_hw"])}
        )
        if previous["options"] != _state(repo_id, saved_spec, options, writer):
            raise ConversionError(
                f"{root} was converted with other options or flags; rerun with the same ones"
            )
        existing = [EpisodeQuality.from_dict(e) for e in previous["episodes"]]
        spec = saved_spec
    if staging.exists() and not resume:
        raise ConversionError(
            f"an interrupted conversion was found at {staging}: pass --resume to continue it, or delete it"
        )
    state_path = staging / STAGING_STATE_FILE
    spec = staged_spec(staging, repo_id, options, writer) or spec
    if spec is None:
        spec = _choose_spec(probes, writer)
    if spec is None:
        spec = DatasetSpec(30, (480, 640), 1)  # every episode is unreadable; each will report why
    (staging / "episodes").mkdir(parents=True, exist_ok=True)
    state_path.write_text(json.dumps(_state(repo_id, spec, options, writer), indent=2) + "\n")
    _remove_unfinished_shards(staging)

    done_before = {q.episode for q in existing}
    shards = {d.name: staging / "episodes" / d.name for d in episode_dirs}
    pending = [d for d in episode_dirs if d.name not in done_before and not shards[d.name].is_dir()]
    if resume and len(pending) < len(episode_dirs):
        say(f"resuming: {len(episode_dirs) - len(pending)} episodes already converted, {len(pending)} to go")

    report = ConversionReport(repo_id=repo_id, root=root)
    # Broken links and episodes of another shape are skipped before any conversion work.
    outliers = _spec_outliers(probes, spec, writer, [d.name for d in pending])
    for error in [*broken, *outliers.values()]:
        report.failures[error.episode] = str(error)
        say(f"error: {error}")
    todo = [d for d in pending if d.name not in outliers]
    bar_eps = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress)
    bar_frames = tqdm(
        total=sum(frame_counts[d.name] for d in todo), desc="frames", unit="fr", disable=not progress
    )

    def collect(result: dict[str, Any]) -> None:
        name = result["episode"]
        if "error" in result:
            report.failures[name] = result["error"]
            say(f"error: {result['error']}")
        else:
            report.converted_now.append(name)
            report.frames_now += result["quality"]["num_frames"]
            for k, v in result["timings"].items():
                report.timings_s[k] = report.timings_s.get(k, 0.0) + v
        bar_eps.update(1)

    if workers > 1:  # share the cores: threads per worker process
        per_worker = max(1, (os.cpu_count() or 1) // workers)
        options = replace(options, threads=min(options.threads, per_worker))
        if writer.encoder_threads is None:
            writer = replace(writer, encoder_threads=per_worker)
    jobs = [(d, shards[d.name], board, options, writer, spec, repo_id) for d in todo]
    try:
        if workers <= 1:
            written = {"frames": bar_frames.n}

            def done(job: tuple, result: dict[str, Any]) -> None:  # complete the bar for skipped frames
                bar_frames.update(max(0, frame_counts[job[0].name] - (bar_frames.n - written["frames"])))
                written["frames"] = bar_frames.n
                collect(result)

            _run_in_this_process(jobs, prefetch, lambda: bar_frames.update(1), done)
        else:
            n_proc = min(workers, len(jobs)) or 1
            pool = ProcessPoolExecutor(
                max_workers=n_proc,
                mp_context=worker_context(),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
            try:
                futures = {pool.submit(_shard_job, job): job[0].name for job in jobs}
                for fut in as_completed(futures):
                    collect(fut.result())
                    bar_frames.update(frame_counts[futures[fut]])
            except BaseException:
                _stop_workers(pool)
                raise
            pool.shutdown(wait=True)
    except KeyboardInterrupt as e:
        bar_eps.close()
        bar_frames.close()
        _remove_unfinished_shards(staging)
        complete = len(done_before) + sum(shards[d.name].is_dir() for d in episode_dirs)
        name = "SIGTERM" if isinstance(e, _Terminated) else "SIGINT"
        raise ConversionInterrupted(name, complete, len(episode_dirs), staging) from e
    bar_eps.close()
    bar_frames.close()

    # Merge: the existing output first, then the finished shards in raw order.
    finished = [d.name for d in episode_dirs if d.name not in done_before and shards[d.name].is_dir()]
    report.episodes = existing
    if finished:
        qualities = existing + [
            EpisodeQuality.from_dict(json.loads((shards[n] / SHARD_QUALITY_FILE).read_text()))
            for n in finished
        ]
        sources = ([root] if existing else []) + [shards[n] for n in finished]
        merged = staging / "merged"
        _merge(repo_id, sources, merged, expected_frames=sum(q.num_frames for q in qualities))
        write_report(merged, qualities, report.failures, _state(repo_id, spec, options, writer))
        write_episode_cameras(merged, qualities)
        _move_into_place(merged, root)
        report.episodes = qualities
    shutil.rmtree(staging, ignore_errors=True)
    report.written = bool(report.episodes)
    if push_to_hub and report.written:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        LeRobotDataset(repo_id, root=root).push_to_hub(private=private)
    report.wall_s = time.perf_counter() - t_start
    return report


def _remove_unfinished_shards(staging: Path) -> None:
    """Delete the shards being written when a run stopped (their writers are gone)."""
    for tmp in (staging / "episodes").glob(".tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)


def _merge(repo_id: str, sources: list[Path], merged: Path, expected_frames: int) -> None:
    """Aggregate ``sources`` into ``merged`` and load it back to check that nothing is missing."""
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.io_utils import load_info
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egoavflow import lerobot_compat

    if merged.exists():
        shutil.rmtree(merged)
    features = load_info(sources[0]).features  # info.json only (the full metadata loads in ~0.3 s)
    # LeRobot's aggregation cannot write 2-D array features untyped, and would embed images into
    # tables that hold none (see lerobot_compat).
    with (
        lerobot_compat.typed_parquet_in_aggregation(features),
        lerobot_compat.skip_image_embedding_without_images(),
    ):
        aggregate_datasets(
            repo_ids=[f"{repo_id}-part{i}" for i in range(len(sources))],
            aggr_repo_id=repo_id,
            roots=sources,
            aggr_root=merged,
            # Appending re-reads typed 2-D columns through pandas, which cannot concatenate them;
            # one data file per source episode avoids that (videos are still concatenated).
            concatenate_data=False,
        )
    check = LeRobotDataset(repo_id, root=merged)
    if check.num_frames != expected_frames:
        raise ConversionError(
            f"merged dataset at {merged} has {check.num_frames} frames, expected {expected_frames}"
        )
    counts = _video_frame_counts(merged)
    for key in check.meta.video_keys:
        n = sum(v for k, v in counts.items() if k.startswith(f"videos/{key}/"))
        if n != expected_frames:
            raise ConversionError(f"merged videos of {key} hold {n} frames, expected {expected_frames}")


def _move_into_place(merged: Path, root: Path) -> None:
    """Put the finished dataset at ``root``; a previous one is removed only after the swap."""
    root.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if root.exists():
        old = root.parent / f".{root.name}.old"
        if old.exists():
            shutil.rmtree(old)
        os.replace(root, old)
    os.replace(merged, root)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def convert_raw_dir(
    raw_dir: str | Path,
    repo_id: str,
    root: str | Path | None = None,
    options: ConversionOptions | None = None,
    video: bool = True,
    depth: bool = False,
    workers: int = 1,
    resume: bool = False,
    push_to_hub: bool = False,
    private: bool | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    vcodec: str = "libsvtav1",
    crf: int | None = None,
    encoder_threads: int | None = None,
    prefetch: bool = True,
    fps: int | None = None,
    n_points: int | None = None,
    image_hw: tuple[int, int] | None = None,
):
    """Convert every episode of ``raw_dir`` into the LeRobotDataset ``repo_id`` at ``root``.

    Bad episodes are reported (one line each, through ``log``) and skipped; the dataset appears at
    ``root`` only once complete (see :func:`write_dataset`). With one
    worker and ``prefetch``, episode k+1 is converted while episode k is encoded (two episodes in
    memory). ``fps``, ``n_points`` and ``image_hw`` fix the dataset's shape (default: the majority of the
    episodes). Returns a :class:`ConversionReport`.
    """
    writer = WriterOptions(
        video=video,
        depth=depth,
        vcodec=vcodec,
        crf=crf,
        encoder_threads=encoder_threads,
        fps=fps,
        n_points=n_points,
        image_hw=tuple(image_hw) if image_hw is not None else None,
    )
    return write_dataset(
        raw_dir,
        repo_id,
        root,
        options or ConversionOptions(),
        writer,
        workers=workers,
        resume=resume,
        push_to_hub=push_to_hub,
        private=private,
        progress=progress,
        log=log,
        prefetch=prefetch,
    )
