"""Sharded conversion on datatrove: a killed run resumes from datatrove's completion markers and the
merged dataset equals a single-process conversion; bad episodes fail alone; the Slurm path submits the
job scripts it should, and those scripts' pipeline, run as Slurm would run it, converts."""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot_egoavflow.conversion import sharded
from lerobot_egoavflow.conversion.dataset_writer import _staging_dir, convert_raw_dir
from lerobot_egoavflow.conversion.quality import read_report

from lerobot_egoavflow.sim.synthetic_recording import SyntheticConfig, write_synthetic_raw

N_EPISODES = 8
N_FRAMES = 8
SMALL = SyntheticConfig(width=320)
REPO = "test/sharded"


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    raw = tmp_path_factory.mktemp("raw")
    write_synthetic_raw(raw, N_EPISODES, N_FRAMES, seed=11, config=SMALL)
    return raw


@pytest.fixture(scope="module")
def reference(raw, tmp_path_factory) -> Path:
    """The same raw folder converted in one process, the way egoavflow-convert does by default."""
    out = tmp_path_factory.mktemp("reference") / "ds"
    report = convert_raw_dir(raw, REPO, out, video=False, progress=False, log=lambda m: None)
    assert report.ok and len(report.episodes) == N_EPISODES
    return out


def _table(root: Path) -> dict[str, np.ndarray]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hf = LeRobotDataset(REPO, root=root).hf_dataset.with_format("numpy")
    return {k: np.asarray(hf[k]) for k in hf.column_names}


def assert_same_dataset(a: Path, b: Path) -> None:
    """Every episode once, the same frames, the same values (quality report and every data column)."""
    ta, tb = _table(a), _table(b)
    assert sorted(ta) == sorted(tb)
    for key in ta:
        np.testing.assert_array_equal(ta[key], tb[key], err_msg=key)
    ra, rb = read_report(a), read_report(b)
    assert [e["episode"] for e in ra["episodes"]] == [e["episode"] for e in rb["episodes"]]
    assert ra["episodes"] == rb["episodes"]


def _cli(raw: Path, out: Path, *extra: str) -> list[str]:
    script = Path(sys.executable).parent / "egoavflow-convert-sharded"
    return [
        str(script),
        "--raw-dir",
        str(raw),
        "--repo-id",
        REPO,
        "--root",
        str(out),
        "--no-video",
        "--no-progress",
        *extra,
    ]


@pytest.mark.slow
def test_killed_sharded_run_resumes_and_equals_a_single_process_conversion(raw, reference, tmp_path):
    out = tmp_path / "ds"
    completions = sharded.logs_dir(out) / "convert" / "completions"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    cmd = _cli(raw, out, "--executor", "local", "--shards", "4", "--workers", "1")
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    deadline = time.monotonic() + 240
    try:  # kill the whole run while it is inside a later shard: at least one task finished, not all
        while time.monotonic() < deadline and proc.poll() is None:
            if completions.is_dir() and len(list(completions.iterdir())) >= 1:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[0].decode()
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    done = sorted(p.name for p in completions.iterdir())
    assert 1 <= len(done) < 4, done
    assert not out.exists()  # nothing truncated at the output

    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert not _staging_dir(out).exists()
    assert_same_dataset(out, reference)


@pytest.mark.usefixtures("single_thread")
def test_a_bad_episode_fails_alone_and_the_other_shards_complete(raw_template, tmp_path):
    bad_raw = tmp_path / "raw"
    shutil.copytree(raw_template, bad_raw)
    # Four episodes in three shards: episode_003 shares shard 0 with episode_000, which still converts.
    (bad_raw / "episode_003" / "cotracker.npz").unlink()
    report_out = tmp_path / "ds"
    code = sharded.main(
        [
            "--raw-dir",
            str(bad_raw),
            "--repo-id",
            REPO,
            "--root",
            str(report_out),
            "--no-video",
            "--no-progress",
            "--shards",
            "3",
            "--workers",
            "1",
        ]
    )
    assert code == 1
    report = read_report(report_out)
    assert [e["episode"] for e in report["episodes"]] == ["episode_000", "episode_001", "episode_002"]
    assert [s["episode"] for s in report["skipped"]] == ["episode_003"]
    assert "cotracker" in report["skipped"][0]["error"]


def test_a_staging_folder_of_other_options_is_refused(raw_template, tmp_path):
    raw = raw_template
    out = tmp_path / "ds"
    plan, _, _ = sharded.plan_conversion(
        raw, REPO, out, sharded.ConversionOptions(), sharded.WriterOptions(video=False), shards=2
    )
    assert plan.episodes_of(0) == ["episode_000", "episode_002"]
    with pytest.raises(sharded.ConversionError, match="other options"):
        sharded.plan_conversion(
            raw, REPO, out, sharded.ConversionOptions(), sharded.WriterOptions(), shards=2
        )
    with pytest.raises(sharded.ConversionError, match="same --shards"):
        sharded.plan_conversion(
            raw, REPO, out, sharded.ConversionOptions(), sharded.WriterOptions(video=False), shards=3
        )


def _fake_slurm(bin_dir: Path, log: Path) -> None:
    """An ``sbatch`` that records each submission (its arguments and the job script) and answers with a
    job id, as the real one does, and the ``scontrol`` a task asks for its node list."""
    script = bin_dir / "sbatch"
    script.write_text(
        "#!/usr/bin/env bash\n"
        f'n=$(ls {log} 2>/dev/null | wc -l); mkdir -p {log}/$n; printf "%s\\n" "$@" > {log}/$n/args; '
        f'cp "${{@: -1}}" {log}/$n/script; echo "Submitted batch job $((1000 + n))"\n'
    )
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    # What a node's ``scontrol show hostnames $SLURM_NODELIST`` prints for one node.
    scontrol = bin_dir / "scontrol"
    scontrol.write_text('#!/usr/bin/env bash\necho "${@: -1}"\n')
    scontrol.chmod(scontrol.stat().st_mode | stat.S_IEXEC)


@pytest.mark.slow
def test_slurm_path_submits_the_conversion_array_then_the_merge(raw, reference, tmp_path, monkeypatch):
    bin_dir, log = tmp_path / "bin", tmp_path / "sbatch_log"
    bin_dir.mkdir()
    _fake_slurm(bin_dir, log)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    out = tmp_path / "ds"
    code = sharded.main(
        [
            "--raw-dir",
            str(raw),
            "--repo-id",
            REPO,
            "--root",
            str(out),
            "--no-video",
            "--executor",
            "slurm",
            "--shards",
            "3",
            "--partition",
            "cpu",
            "--time",
            "01:30:00",
            "--cpus-per-task",
            "6",
            "--mem-per-cpu-gb",
            "3",
            "--max-parallel",
            "2",
            "--sbatch",
            "account=robots",
        ]
    )
    assert code == 0
    submissions = sorted(log.iterdir(), key=lambda p: int(p.name))
    scripts = [(p / "script").read_text() for p in submissions]
    args = [(p / "args").read_text().split() for p in submissions]
    # datatrove submits the conversion array and its stats merge, then the merge job (after the
    # conversion) and its stats.
    convert_script = next(s for s in scripts if "--job-name=egoavflow-convert\n" in s)
    for directive in (
        "--partition=cpu",
        "--time=01:30:00",
        "--cpus-per-task=6",
        "--mem-per-cpu=3G",
        "--array=0-2%2",
        "--account=robots",
    ):
        assert f"#SBATCH {directive}\n" in convert_script, directive
    assert "launch_pickled_pipeline" in convert_script
    assert f"source {Path(sys.executable).parent / 'activate'}" in convert_script
    merge_index = next(i for i, s in enumerate(scripts) if "--job-name=egoavflow-convert-merge\n" in s)
    assert "--dependency=afterok:1000" in args[merge_index]
    assert "#SBATCH --array=0-0" in scripts[merge_index]

    # Run the pickled pipelines as the Slurm array tasks would, then the merge job.
    staging = sharded.logs_dir(out)
    launcher = Path(sys.executable).parent / "launch_pickled_pipeline"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "SLURM_NODELIST": "node1"}

    def run_array_task(step: str, task: int) -> None:
        done = subprocess.run(
            [str(launcher), str(staging / step / "executor.pik")],
            env={**env, "SLURM_ARRAY_TASK_ID": str(task), "RUN_OFFSET": "0"},
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert done.returncode == 0, done.stderr[-3000:]

    for task in range(3):
        run_array_task("convert", task)
    assert len(list((staging / "convert" / "completions").iterdir())) == 3
    assert not out.exists()
    run_array_task("merge", 0)
    assert_same_dataset(out, reference)
    assert json.loads((out / "meta" / "info.json").read_text())["total_episodes"] == N_EPISODES
