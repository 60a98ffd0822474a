"""The benchmark's settings (:class:`BenchmarkConfig`, ``--quick``'s sizes) and a results folder's
resumable state: ``config.json`` (the folder's settings, checked on resume) and ``<task>/state.json``
(the finished stages)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from lerobot_egoavflow.experiments.benchmark.records import write_json
from lerobot_egoavflow.sim.tasks import TASK_NAMES

# The view strategies, all with EgoAVFlow's robot policy pi_r (Table I's upper part).
VIEW_METHODS = ("egoavflow", "hvi", "fixed")
# The robot-policy baselines of section V-C, all with EgoAVFlow's view planning (pi_v with SVDD): LeRobot's
# diffusion policy trained on the same human demonstrations, on the egocentric images (Phantom /
# AMPLIFY-style; the demonstration images show the human hand) or on the 3D flow points (EgoZero-style),
# each with the proprioception.
BASELINE_METHODS = ("image_diffusion", "points_diffusion")
METHODS = VIEW_METHODS + BASELINE_METHODS
METHOD_LABELS = {
    "egoavflow": "EgoAVFlow",
    "hvi": "HVI",
    "fixed": "Best fixed view",
    "image_diffusion": "Diffusion on images",
    "points_diffusion": "Diffusion on 3D points",
}
# The policy's view_sampling per method (the baselines' camera follows EgoAVFlow's SVDD plan).
METHOD_VIEW_SAMPLING = {
    "egoavflow": "svdd",
    "hvi": "prior",
    "fixed": "prior",
    "image_diffusion": "svdd",
    "points_diffusion": "svdd",
}
# What each baseline's diffusion policy observes besides observation.state.
BASELINE_INPUTS = {"image_diffusion": "images", "points_diffusion": "points"}
# Rows of the success tables, top to bottom (the paper's order: baselines first, EgoAVFlow last).
TABLE_ORDER = ("hvi", "fixed", "image_diffusion", "points_diffusion", "egoavflow")
EVAL_SEED_BASE = 0  # evaluation episode seeds: 0, 1, ... (the same for every method)
CALIBRATION_SEED_BASE = 1000  # best-fixed-view calibration seeds, disjoint from the evaluation seeds


@dataclass
class BenchmarkConfig:
    """Everything that decides a results folder's content (``config.json`` records it)."""

    tasks: tuple[str, ...] = TASK_NAMES  # tasks to run (paper: all four)
    methods: tuple[str, ...] = VIEW_METHODS  # methods to evaluate (BASELINE_METHODS with --baselines)
    n_demos: int = 150  # simulated egocentric human demonstrations per task (paper: 150)
    demo_seed: int = 0  # seed of the demonstrations
    preset: str = "default"  # policy size preset: "default" (paper size) or "small" (CPU)
    hidden_dim: int | None = None  # override of the preset's transformer width
    num_heads: int | None = None  # override of the preset's attention heads
    relative_actions: bool = False  # pi_r / pi_v predict offsets from the current pose (paper: absolute)
    view_prediction_type: str = "epsilon"  # pi_v's network output: "epsilon" (the policy's) or "sample" (x0)
    train_steps: int = 30_000  # lerobot-train steps
    batch_size: int = 128  # lerobot-train batch size (public code: 128)
    num_workers: int = 4  # lerobot-train data loader workers
    # EgoAVFlow's loss compiled by torch.compile (the policy's compile_training: the same loss and
    # gradients; docs/policy.md "Step counts" has the steps it buys).
    compile_training: bool = False
    train_seed: int = 0  # lerobot-train seed
    device: str = "auto"  # "auto" (cuda if available), "cpu" or "cuda", for training and evaluation
    # The robot-policy baselines (LeRobot's diffusion policy through lerobot-train; the rest as above):
    baseline_train_steps: int | None = None  # their lerobot-train steps (None: train_steps)
    # Their U-Net widths (LeRobot: 512, 1024, 2048): about the parameters of the small preset 128 wide.
    baseline_down_dims: tuple[int, ...] = (64, 128, 256)
    baseline_image_size: tuple[int, int] = (120, 160)  # images resized to (H, W) before the ResNet-18
    n_episodes: int = 25  # evaluation episodes per task and method (paper: 25)
    episode_length: int = 80  # control steps before an episode is cut (20 s at 4 Hz)
    start_pose: str = "demonstrations"  # WidowX start: nearest to a typical first hand pose, or "home"
    fit_samples: int = 100  # training frames pi_r's plans are checked against (training_fit)
    n_calibration: int = 10  # calibration seeds for the best fixed view
    coverage_views: str = "library"  # fixed views of the coverage analysis: "library" or "ring"
    coverage_points: str = "object"  # query points coverage counts: "object" or "all"
    coverage_max_views: int | None = None  # subsample the library views for the coverage analysis
    # Evaluation variants (ablations of a trained folder; each has its own eval_<name>/ and
    # variants/<name>/ outputs, and may differ from the folder's other evaluations):
    n_action_steps: int | None = None  # H, steps executed per plan (None: the trained policy's, paper 12)
    oracle_tracking: bool = False  # the policy observes every query point at its true position, seen
    perception: str = "truth"  # the flow the policy observes: the simulator's ("truth") or tracked ("live")
    quick: bool = False  # the small version (set by --quick)

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in TASK_NAMES]
        if bad:
            raise ValueError(f"--tasks: unknown task(s) {bad}; choose from {list(TASK_NAMES)}")
        if self.start_pose not in ("demonstrations", "home"):
            raise ValueError(f"start_pose must be 'demonstrations' or 'home', got {self.start_pose!r}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"--methods: unknown method(s) {bad}; choose from {list(METHODS)}")
        if self.preset not in ("default", "small"):
            raise ValueError(f"--preset must be 'default' or 'small', got {self.preset!r}")
        if self.view_prediction_type not in ("epsilon", "sample"):
            raise ValueError(
                f"--view-prediction-type must be 'epsilon' or 'sample', got {self.view_prediction_type!r}"
            )
        self.baseline_down_dims = tuple(int(d) for d in self.baseline_down_dims)
        self.baseline_image_size = tuple(int(d) for d in self.baseline_image_size)
        if self.baseline_train_steps is not None and self.baseline_train_steps < 1:
            raise ValueError(f"--baseline-steps must be at least 1, got {self.baseline_train_steps}")
        if not self.baseline_down_dims or min(self.baseline_down_dims) < 1:
            raise ValueError(f"--baseline-down-dims must be positive widths, got {self.baseline_down_dims}")
        if len(self.baseline_image_size) != 2 or min(self.baseline_image_size) < 8:
            raise ValueError(
                f"--baseline-image-size must be H W of at least 8, got {self.baseline_image_size}"
            )
        for name in ("n_demos", "train_steps", "batch_size", "n_episodes", "episode_length", "n_calibration"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.perception not in ("truth", "live"):
            raise ValueError(f"--perception must be 'truth' or 'live', got {self.perception!r}")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"--n-action-steps must be at least 1, got {self.n_action_steps}")

    @property
    def baselines(self) -> tuple[str, ...]:
        """The robot-policy baselines among the methods."""
        return tuple(m for m in self.methods if m in BASELINE_METHODS)

    @property
    def eval_seeds(self) -> list[int]:
        return [EVAL_SEED_BASE + i for i in range(self.n_episodes)]

    @property
    def calibration_seeds(self) -> list[int]:
        return [CALIBRATION_SEED_BASE + i for i in range(self.n_calibration)]

    def resolved_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @property
    def variant(self) -> str:
        """The evaluation variant's name ("" for the benchmark itself): ``H6``, ``oracle``, ``H6_oracle``."""
        parts = [f"H{self.n_action_steps}"] if self.n_action_steps is not None else []
        parts += ["oracle"] if self.oracle_tracking else []
        parts += ["live"] if self.perception == "live" else []
        return "_".join(parts)


EVALUATION_VARIANT_FIELDS = ("n_action_steps", "oracle_tracking", "perception")


def eval_dir(task_dir: Path, config: BenchmarkConfig) -> Path:
    """Where a task's episode records go: ``eval/``, or ``eval_<variant>/`` for an evaluation variant."""
    return task_dir / (f"eval_{config.variant}" if config.variant else "eval")


def outputs_dir(out: Path, config: BenchmarkConfig) -> Path:
    """Where ``results.json`` and its tables and figures go: ``out``, or ``out/variants/<variant>``."""
    return out / "variants" / config.variant if config.variant else out


def quick_config(tasks: tuple[str, ...] = ("spray",)) -> BenchmarkConfig:
    """The ``--quick`` sizes: a few demos, a few training steps of a tiny model, one short episode."""
    return BenchmarkConfig(
        tasks=tasks,
        n_demos=2,
        preset="small",
        hidden_dim=32,
        num_heads=2,
        train_steps=2,
        batch_size=4,
        num_workers=0,
        device="cpu",
        n_episodes=1,
        episode_length=14,
        n_calibration=1,
        coverage_max_views=60,
        fit_samples=10,
        baseline_down_dims=(16, 32),
        baseline_image_size=(24, 32),
        quick=True,
    )


class TaskState:
    """``<out>/<task>/state.json``: which stages of a task are finished, with what they produced."""

    def __init__(self, task_dir: Path):
        self.path = task_dir / "state.json"
        self.data: dict = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, stage: str) -> bool:
        return stage in self.data

    def get(self, stage: str) -> dict:
        return self.data[stage]

    def mark(self, stage: str, info: dict) -> None:
        self.data[stage] = info
        write_json(self.path, self.data)


def check_config(out: Path, config: BenchmarkConfig) -> None:
    """Refuse to mix two configurations in one results folder (resume needs the same arguments)."""
    path = out / "config.json"
    current = config.to_dict()
    defaults = BenchmarkConfig().to_dict()  # a setting added since the folder was made has its default
    if path.exists():
        saved = json.loads(path.read_text())
        # Evaluation sizes may grow on resume (more episodes, more tasks), evaluation variants have
        # folders of their own, and how fast a step runs (device, loader workers, the compiled loss)
        # does not change what is learned; everything else must match.
        growable = {
            "n_episodes",
            "tasks",
            "methods",
            "device",
            "num_workers",
            "compile_training",
            *EVALUATION_VARIANT_FIELDS,
        }
        # Folders made before pi_v's output was a setting, or while its default was "the policy's
        # prediction_type", trained pi_v with x0.
        if saved.get("view_prediction_type") is None:
            saved["view_prediction_type"] = "sample"
        saved = {**defaults, **saved}
        diff = [k for k in current if k not in growable and saved[k] != current[k]]
        if diff:
            details = ", ".join(f"{k}: saved {saved[k]!r}, now {current[k]!r}" for k in diff)
            raise ValueError(
                f"{path}: this results folder was made with other settings ({details}); "
                "rerun with the same arguments to resume, pass --fresh to start over, or choose another --out"
            )
    out.mkdir(parents=True, exist_ok=True)
    # config.json describes the folder (its training and main evaluation); a variant's settings are
    # in its own results.json.
    write_json(path, {**current, **{k: defaults[k] for k in EVALUATION_VARIANT_FIELDS}})
