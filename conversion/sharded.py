"""Sharded conversion on datatrove: one task per shard of episodes, on this machine or on a Slurm cluster.

LeRobot ports large datasets the same way (its ``examples/port_datasets``): datatrove runs one task per
shard, each task writes LeRobot datasets, and LeRobot's ``aggregate_datasets`` merges them. Here a
task converts its share of the raw episodes, each into its own one-episode dataset in the staging
folder (``.<name>.partial/episodes/<episode>``, written atomically by
:func:`~lerobot_egoavflow.conversion.dataset_writer.convert_to_shard`), so the staging layout is the one
``egoavflow-convert`` uses and either tool can finish what the other began. datatrove's completion
markers (``.<name>.datatrove/convert/completions/<rank>``) make a rerun skip the tasks that
finished; inside a task that was killed, the episodes already written are skipped too. datatrove's
logs, stats and (for Slurm) job scripts are kept beside the dataset in ``.<name>.datatrove/``.

A bad episode fails alone: its one error line is logged and kept in ``failures/<episode>.json``, its
task still completes, and the merge reports it (exit status 1, as ``egoavflow-convert``). The merge
(in this process for ``--executor local``, a dependent one-task Slurm job for ``--executor slurm``)
aggregates the finished shards in the raw folder's order, writes the merged quality report and moves
the dataset into place; ``--push-to-hub`` uploads the merged result.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .cli import build_parser as build_convert_parser
from .cli import options_from_args
from .convert import ConversionOptions
from .dataset_writer import (
    SHARD_QUALITY_FILE,
    STAGING_STATE_FILE,
    ConversionError,
    ConversionReport,
    DatasetSpec,
    WriterOptions,
    _choose_spec,
    _error_result,
    _merge,
    _move_into_place,
    _output_lock,
    _probe_all,
    _staging_dir,
    _state,
    convert_to_shard,
    staged_spec,
)
from .quality import REPORT_FILE, EpisodeQuality, format_report, write_report
from .raw_format import RawFormatError, list_episode_dirs, read_board

PLAN_FILE = "sharded_plan.json"
FAILURES_DIR = "failures"


def logs_dir(root: str | Path) -> Path:
    """datatrove's logging folder of the conversion to ``root``: task logs, stats, completion markers."""
    root = Path(root)
    return root.parent / f".{root.name}.datatrove"


@dataclass
class ShardPlan:
    """Everything a task needs, written once to the staging folder (tasks on other nodes read it there)."""

    raw_dir: str  # the raw folder (board.json and one folder per episode)
    repo_id: str  # dataset id of the merged result
    root: str  # the merged dataset's folder
    staging: str  # ``.<name>.partial`` beside ``root``
    episodes: list[str]  # raw episode folder names, in the merged dataset's order
    shards: int  # number of datatrove tasks; task r converts ``episodes[r::shards]``
    spec: dict[str, Any]  # the dataset's fps, image size and number of query points
    options: dict[str, Any] = field(default_factory=dict)  # ConversionOptions, as saved by dataset_writer
    writer: dict[str, Any] = field(default_factory=dict)  # WriterOptions

    def episodes_of(self, rank: int) -> list[str]:
        return self.episodes[rank :: self.shards]


def plan_conversion(
    raw_dir: str | Path,
    repo_id: str,
    root: str | Path,
    options: ConversionOptions,
    writer: WriterOptions,
    shards: int,
) -> tuple[ShardPlan, ConversionOptions, WriterOptions]:
    """Validate the inputs and prepare (or reopen) the staging folder; returns the plan.

    A staging folder left by an interrupted run is reused when it was started with the same options
    (datatrove then skips the finished tasks); with other options it is refused, as by
    ``egoavflow-convert``.
    """
    raw, root = Path(raw_dir), Path(root)
    if shards < 1:
        raise ConversionError("--shards must be >= 1")
    read_board(raw)  # fail before any task starts when the board file is bad
    episode_dirs = list_episode_dirs(raw)
    if not episode_dirs:
        raise ConversionError(f"{raw}: no episode folders found")
    if root.exists() and any(root.iterdir()):
        raise ConversionError(
            f"{root} already exists; choose another --root (egoavflow-convert --resume adds episodes to it)"
        )
    staging = _staging_dir(root)
    state_path = staging / STAGING_STATE_FILE
    spec = staged_spec(staging, repo_id, options, writer)
    if spec is None:  # a new conversion: markers of an earlier one to this root must not count
        for step in ("convert", "merge"):
            shutil.rmtree(logs_dir(root) / step / "completions", ignore_errors=True)
        spec = _choose_spec(_probe_all(episode_dirs)[0], writer)  # outliers fail alone in their task
    if spec is None:
        spec = DatasetSpec(30, (480, 640), 1)  # every episode is unreadable; each will report why
    plan_path = staging / PLAN_FILE
    if plan_path.is_file():
        previous = json.loads(plan_path.read_text())
        if previous["shards"] != shards or previous["episodes"] != [d.name for d in episode_dirs]:
            raise ConversionError(
                f"{staging} was started with {previous['shards']} shards over "
                f"{len(previous['episodes'])} episodes; rerun with the same --shards and raw folder"
            )
    (staging / "episodes").mkdir(parents=True, exist_ok=True)
    (staging / FAILURES_DIR).mkdir(exist_ok=True)
    state = _state(repo_id, spec, options, writer)
    state_path.write_text(json.dumps(state, indent=2) + "\n")
    plan = ShardPlan(
        raw_dir=str(raw.resolve()),
        repo_id=repo_id,
        root=str(root.resolve()),
        staging=str(staging.resolve()),
        episodes=[d.name for d in episode_dirs],
        shards=shards,
        spec=state["spec"],
        options=state["options"],
        writer=state["writer"],
    )
    plan_path.write_text(json.dumps(plan.__dict__, indent=2) + "\n")
    return plan, options, writer


class ConvertShard:
    """datatrove pipeline step: task ``rank`` converts its share of episodes (a bad one never raises)."""

    def __init__(self, plan: ShardPlan, options: ConversionOptions, writer: WriterOptions):
        self.plan = plan
        self.options = options
        self.writer = writer

    def __call__(self, data, rank: int = 0, world_size: int = 1):
        import cv2
        import datasets
        import torch
        from datatrove.utils.logging import logger as datatrove_logger
        from lerobot_egoavflow.conversion.dataset_writer import _quiet_writer_output

        torch.set_num_threads(1)  # the task's share of the cores, as in egoavflow-convert's workers
        cv2.setNumThreads(1)
        datasets.disable_progress_bars()
        plan = self.plan
        staging = Path(plan.staging)
        board = read_board(plan.raw_dir)
        spec = DatasetSpec(plan.spec["fps"], tuple(plan.spec["image_hw"]), plan.spec["n_points"])
        with _quiet_writer_output():
            for name in plan.episodes_of(rank):
                shard = staging / "episodes" / name
                failure = staging / FAILURES_DIR / f"{name}.json"
                if shard.is_dir():
                    continue  # written before this task was interrupted
                for tmp in shard.parent.glob(f".tmp-{name}-*"):
                    shutil.rmtree(tmp, ignore_errors=True)
                episode_dir = Path(plan.raw_dir) / name
                try:
                    convert_to_shard(episode_dir, shard, board, self.options, self.writer, spec, plan.repo_id)
                    failure.unlink(missing_ok=True)
                except Exception as e:  # a bad episode: its line is kept, the task goes on
                    result = _error_result(episode_dir, e)
                    failure.write_text(json.dumps(result) + "\n")
                    # In the task's log file only: the merge's report prints each skipped episode once.
                    datatrove_logger.debug("error: {}", result["error"])
        return data


class MergeShards:
    """datatrove pipeline step (one task): aggregate the finished shards into the dataset at ``root``."""

    def __init__(self, plan: ShardPlan, push_to_hub: bool = False, private: bool | None = None):
        self.plan = plan
        self.push_to_hub = push_to_hub
        self.private = private

    def __call__(self, data=None, rank: int = 0, world_size: int = 1):
        report = merge_shards(self.plan, push_to_hub=self.push_to_hub, private=self.private)
        print(format_report(report.episodes, report.failures))  # into the merge job's Slurm log
        return data


def merge_shards(plan: ShardPlan, push_to_hub: bool = False, private: bool | None = None) -> ConversionReport:
    """The finished shards, in the raw folder's order, merged into one dataset with its quality report."""
    staging, root = Path(plan.staging), Path(plan.root)
    report = ConversionReport(repo_id=plan.repo_id, root=root)
    finished = []
    for name in plan.episodes:
        failure = staging / FAILURES_DIR / f"{name}.json"
        if (staging / "episodes" / name).is_dir():
            finished.append(name)
        elif failure.is_file():
            report.failures[name] = json.loads(failure.read_text())["error"]
        else:
            raise ConversionError(
                f"episode '{name}' has neither a finished shard nor an error in {staging}: "
                "a task did not finish; rerun the same command to complete it"
            )
    if finished:
        qualities = [
            EpisodeQuality.from_dict(json.loads((staging / "episodes" / n / SHARD_QUALITY_FILE).read_text()))
            for n in finished
        ]
        merged = staging / "merged"
        _merge(
            plan.repo_id,
            [staging / "episodes" / n for n in finished],
            merged,
            expected_frames=sum(q.num_frames for q in qualities),
        )
        state = json.loads((staging / STAGING_STATE_FILE).read_text())
        write_report(merged, qualities, report.failures, state)
        _move_into_place(merged, root)
        report.episodes = qualities
        report.converted_now = finished
        report.frames_now = sum(q.num_frames for q in qualities)
    shutil.rmtree(staging, ignore_errors=True)
    shutil.rmtree(logs_dir(root) / "convert" / "completions", ignore_errors=True)  # the logs stay
    report.written = bool(report.episodes)
    if push_to_hub and report.written:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        LeRobotDataset(plan.repo_id, root=root).push_to_hub(private=private)
    return report


@dataclass
class SlurmOptions:
    """The Slurm job's resources (datatrove's ``SlurmPipelineExecutor`` arguments)."""

    partition: str  # partition (queue) of the conversion tasks and of the merge
    time: str = "04:00:00"  # wall-time limit of one task, HH:MM:SS
    cpus_per_task: int = 4  # cores per task (decoding, board detection and encoding use them)
    mem_per_cpu_gb: int = 4  # memory per core, GB (one episode of 640x480 video is held in memory)
    max_parallel: int = -1  # at most this many tasks at once (-1: as the cluster allows)
    job_name: str = "egoavflow-convert"  # Slurm job name (the merge job gets a "-merge" suffix)
    qos: str = ""  # quality of service, when the cluster needs one
    env_command: str | None = None  # shell line that sets up Python on the nodes (default: this venv)
    sbatch_args: dict[str, str] = field(default_factory=dict)  # any other #SBATCH directives


def local_executors(plan: ShardPlan, options: ConversionOptions, writer: WriterOptions, workers: int):
    """The conversion as a datatrove ``LocalPipelineExecutor`` (``workers`` tasks at a time)."""
    from datatrove.executor import LocalPipelineExecutor

    return LocalPipelineExecutor(
        pipeline=[ConvertShard(plan, options, writer)],
        tasks=plan.shards,
        workers=min(workers, plan.shards),
        logging_dir=str(logs_dir(plan.root) / "convert"),
        start_method="forkserver",
    )


def slurm_executors(
    plan: ShardPlan,
    options: ConversionOptions,
    writer: WriterOptions,
    slurm: SlurmOptions,
    push_to_hub: bool = False,
    private: bool | None = None,
):
    """The conversion tasks and the merge as two ``SlurmPipelineExecutor`` jobs, the merge after the
    conversion (``afterok``). ``merge.run()`` submits both."""
    from datatrove.executor import SlurmPipelineExecutor

    env_command = slurm.env_command or f"source {Path(sys.executable).parent / 'activate'}"
    common = {
        "partition": slurm.partition,
        "qos": slurm.qos,
        "env_command": env_command,
        "sbatch_args": dict(slurm.sbatch_args),
        "mail_type": "NONE",
    }
    logs = logs_dir(plan.root)
    convert = SlurmPipelineExecutor(
        pipeline=[ConvertShard(plan, options, writer)],
        tasks=plan.shards,
        workers=slurm.max_parallel,
        time=slurm.time,
        cpus_per_task=slurm.cpus_per_task,
        mem_per_cpu_gb=slurm.mem_per_cpu_gb,
        job_name=slurm.job_name,
        logging_dir=str(logs / "convert"),
        **common,
    )
    merge = SlurmPipelineExecutor(
        pipeline=[MergeShards(plan, push_to_hub=push_to_hub, private=private)],
        tasks=1,
        time=slurm.time,
        cpus_per_task=1,
        mem_per_cpu_gb=max(4, slurm.mem_per_cpu_gb),
        job_name=f"{slurm.job_name}-merge",
        logging_dir=str(logs / "merge"),
        depends=convert,
        **common,
    )
    return convert, merge


def convert_sharded_local(
    raw_dir: str | Path,
    repo_id: str,
    root: str | Path,
    options: ConversionOptions | None = None,
    writer: WriterOptions | None = None,
    shards: int = 4,
    workers: int = 1,
    push_to_hub: bool = False,
    private: bool | None = None,
) -> ConversionReport:
    """Convert ``raw_dir`` as ``shards`` datatrove tasks on this machine, then merge (resumable)."""
    options = options or ConversionOptions()
    writer = writer or WriterOptions()
    if workers > 1:  # share the cores, as egoavflow-convert --workers does
        from dataclasses import replace

        per_worker = max(1, (os.cpu_count() or 1) // workers)
        options = replace(options, threads=min(options.threads, per_worker))
        if writer.encoder_threads is None:
            writer = replace(writer, encoder_threads=per_worker)
    with _output_lock(Path(root)):
        plan, options, writer = plan_conversion(raw_dir, repo_id, root, options, writer, shards)
        executor = local_executors(plan, options, writer, workers)
        executor.run()
        incomplete = executor.get_incomplete_ranks()
        if incomplete:
            raise ConversionError(
                f"tasks {incomplete} did not finish; rerun the same command to complete them"
            )
        return merge_shards(plan, push_to_hub=push_to_hub, private=private)


def build_parser() -> argparse.ArgumentParser:
    """``egoavflow-convert``'s options plus the executor's."""
    p = build_convert_parser()
    p.prog = "egoavflow-convert-sharded"
    p.description = (
        "Convert egocentric recordings like egoavflow-convert, as datatrove tasks (one per shard of "
        "episodes) on this machine or on a Slurm cluster, then merge the shards into one dataset."
    )
    x = p.add_argument_group("sharding (datatrove)")
    x.add_argument("--executor", choices=["local", "slurm"], default="local", help="where the tasks run")
    x.add_argument(
        "--shards", type=int, default=None, help="datatrove tasks (default: local 2x workers, slurm 64)"
    )
    s = p.add_argument_group("slurm (with --executor slurm)")
    s.add_argument("--partition", default=None, help="Slurm partition")
    s.add_argument("--time", default="04:00:00", help="wall-time limit per task")
    s.add_argument("--cpus-per-task", type=int, default=4, help="cores per task")
    s.add_argument("--mem-per-cpu-gb", type=int, default=4, help="memory per core, GB")
    s.add_argument("--max-parallel", type=int, default=-1, help="at most this many tasks at once")
    s.add_argument("--job-name", default="egoavflow-convert", help="Slurm job name")
    s.add_argument("--qos", default="", help="Slurm quality of service")
    s.add_argument("--env-command", default=None, help="shell line that sets up Python on the nodes")
    s.add_argument(
        "--sbatch", action="append", default=[], metavar="KEY=VALUE", help="another #SBATCH directive"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    os.environ.setdefault("SVT_LOG", "1")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.workers < 1:
        print("error: --workers must be >= 1", file=sys.stderr)
        return 2
    if args.resume:
        print(
            "error: sharded conversions resume by rerunning the same command (no --resume)", file=sys.stderr
        )
        return 2
    from lerobot.utils.constants import HF_LEROBOT_HOME

    root = args.root if args.root is not None else HF_LEROBOT_HOME / args.repo_id
    writer = WriterOptions(
        video=not args.no_video,
        depth=args.depth,
        vcodec=args.vcodec,
        crf=args.crf,
        encoder_threads=args.encoder_threads,
        fps=args.fps,
        n_points=args.n_points,
        image_hw=tuple(args.image_size) if args.image_size is not None else None,
    )
    options = options_from_args(args)
    try:
        if args.executor == "local":
            shards = args.shards or 2 * args.workers
            report = convert_sharded_local(
                args.raw_dir,
                args.repo_id,
                root,
                options,
                writer,
                shards=shards,
                workers=args.workers,
                push_to_hub=args.push_to_hub,
                private=args.private or None,
            )
        else:
            if not args.partition:
                print("error: --executor slurm needs --partition", file=sys.stderr)
                return 2
            sbatch = dict(kv.split("=", 1) if "=" in kv else (kv, "") for kv in args.sbatch)
            slurm = SlurmOptions(
                partition=args.partition,
                time=args.time,
                cpus_per_task=args.cpus_per_task,
                mem_per_cpu_gb=args.mem_per_cpu_gb,
                max_parallel=args.max_parallel,
                job_name=args.job_name,
                qos=args.qos,
                env_command=args.env_command,
                sbatch_args=sbatch,
            )
            with _output_lock(Path(root)):
                plan, options, writer = plan_conversion(
                    args.raw_dir, args.repo_id, root, options, writer, args.shards or 64
                )
            _, merge = slurm_executors(plan, options, writer, slurm, args.push_to_hub, args.private or None)
            merge.run()  # submits the conversion array job, then the merge job after it
            print(
                f"submitted {plan.shards} conversion tasks and the merge as Slurm jobs; logs and job "
                f"scripts in {logs_dir(plan.root)}; rerun the same command to resume"
            )
            return 0
    except (RawFormatError, ConversionError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_report(report.episodes, report.failures))
    if not report.written:
        print(
            f"no episode could be converted ({len(report.failures)} skipped); no dataset written",
            file=sys.stderr,
        )
        return 1
    print(
        f"{len(report.episodes)} episodes in the dataset, {len(report.failures)} skipped: {report.root} "
        f"(report: {report.root / REPORT_FILE})"
    )
    return 0 if report.ok else 1
