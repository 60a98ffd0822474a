"""``egoavflow-benchmark``: the paper's simulation experiments (section V), resumable, in one folder.

Per task: simulate egocentric human demonstrations -> convert them to a LeRobotDataset ->
``lerobot-train --policy.type=egoavflow`` -> evaluate three view strategies with the same trained
robot policy pi_r on the same seeded episodes:

* ``egoavflow``: pi_v sampled by SVDD with the visibility-aware reward (the paper's method);
* ``hvi``: pi_v sampled by plain DDIM (Human Viewpoint Imitation, section V-B);
* ``fixed``: the camera held at the best fixed view of the viewpoint library, picked on calibration
  seeds by :func:`lerobot_egoavflow.sim.oracle.best_fixed_view` (the policy's camera output is
  replaced; its gripper output is used as is).

With ``--baselines``, the robot-policy baselines of section V-C (:mod:`.baselines`) join them: LeRobot's
``diffusion`` policy trained by ``lerobot-train`` on the same demonstrations, on the egocentric images
(``image_diffusion``) or on the 3D flow points (``points_diffusion``), driving the WidowX while
EgoAVFlow's view planning drives the camera.

Three success criteria are recorded per episode: strict (70 % of the object's points visible at every
step), in the image (the same, occlusion ignored) and one point seen (at least one of the object's
points visible, occlusion counted, at every step: the paper's sentence read literally).

It also runs the coverage analysis of section V-A (:mod:`lerobot_egoavflow.experiments.coverage`) and writes
``results.json``, ``results.md`` (Table I in the paper's style with the ratio to the second-best
method, mean R_vis with standard errors, the failure breakdown of section V-D and the logged SVDD
candidates), ``r_vis.png``, ``failures.png`` and ``<task>/coverage.png``.

Every stage is checkpointed under ``<out>/<task>/`` (``state.json`` records finished stages,
``eval/<method>.jsonl`` one line per finished episode, lerobot-train's own checkpoints), so an
interrupted run continues where it stopped when started again with the same arguments.

Evaluation variants (``--n-action-steps``, ``--oracle-tracking``) evaluate the trained policies of a
folder once more under another setting, into ``<task>/eval_<variant>/`` and ``variants/<variant>/``:
the ablations that tell why a method fails (docs/results.md).

Modules, lowest first: :mod:`.records` (the episode record and the folder's JSON files),
:mod:`.config` (settings and resumable state), :mod:`.statistics`, :mod:`.rollout` (the in-process
episode loop, :class:`PolicyRunner`), :mod:`.baselines` (the baselines' datasets, training arguments
and rollout policy), :mod:`.reports` (Markdown and figures), :mod:`.stages` (every stage and
:func:`run_benchmark`), :mod:`.cli` (``main``).
"""

from lerobot_egoavflow.experiments.benchmark.cli import build_parser, config_from_args, main
from lerobot_egoavflow.experiments.benchmark.config import (
    BASELINE_METHODS,
    METHOD_LABELS,
    METHODS,
    VIEW_METHODS,
    BenchmarkConfig,
    TaskState,
    check_config,
    eval_dir,
    outputs_dir,
    quick_config,
)
from lerobot_egoavflow.experiments.benchmark.records import (
    FAILURE_CATEGORIES,
    RESULTS_SCHEMA_VERSION,
    SCHEMA_VERSION,
    EpisodeRecord,
    ReplanRecord,
    read_records,
)
from lerobot_egoavflow.experiments.benchmark.reports import markdown_tables, write_outputs
from lerobot_egoavflow.experiments.benchmark.rollout import PolicyRunner, evaluation_threads, training_fit
from lerobot_egoavflow.experiments.benchmark.stages import (
    demonstration_start_pose,
    run_benchmark,
    trained_policy_dir,
)
from lerobot_egoavflow.experiments.benchmark.statistics import (
    aggregate,
    compare_methods,
    mean_and_se,
    success_ratio,
    summarize_method,
    wilson_interval,
)

__all__ = [
    "BASELINE_METHODS",
    "FAILURE_CATEGORIES",
    "METHODS",
    "METHOD_LABELS",
    "RESULTS_SCHEMA_VERSION",
    "SCHEMA_VERSION",
    "VIEW_METHODS",
    "BenchmarkConfig",
    "EpisodeRecord",
    "PolicyRunner",
    "ReplanRecord",
    "TaskState",
    "aggregate",
    "build_parser",
    "check_config",
    "compare_methods",
    "config_from_args",
    "demonstration_start_pose",
    "eval_dir",
    "evaluation_threads",
    "main",
    "markdown_tables",
    "mean_and_se",
    "outputs_dir",
    "quick_config",
    "read_records",
    "run_benchmark",
    "success_ratio",
    "summarize_method",
    "trained_policy_dir",
    "training_fit",
    "wilson_interval",
    "write_outputs",
]
