"""The benchmark's outputs: ``results.md`` (Table I in the paper's style with the ratio to the second-best
method, success in the image, mean R_vis, the paired comparisons, the failure breakdown of section V-D,
coverage, the logged SVDD candidates, the training fit, wall times), ``results.json``, ``r_vis.png``
and ``failures.png``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lerobot_egoavflow.experiments.benchmark.config import (
    BASELINE_METHODS,
    EVAL_SEED_BASE,
    METHOD_LABELS,
    TABLE_ORDER,
)
from lerobot_egoavflow.experiments.benchmark.records import FAILURE_CATEGORIES, write_json

FAILURE_LABELS = {
    "grasp_failure": "Grasping failure",
    "out_of_view": "Out-of-viewpoint",
    "object_pose_failure": "Object pose failure",
}
METHOD_COLOURS = {
    "egoavflow": "#FBD35A",
    "hvi": "#7F9FC0",
    "fixed": "#9A9A9A",
    "image_diffusion": "#C9856B",
    "points_diffusion": "#8DB58A",
}
TASK_LABELS = {"spray": "Spray", "doll": "Doll", "toilet_paper": "Toilet Paper", "towel": "Towel"}


def _fmt_ratio(ratio: float | None) -> str:
    if ratio is None:
        return "n/a"
    return "×∞" if math.isinf(ratio) else f"×{ratio:.1f}"


def markdown_tables(results: dict) -> str:
    """Table I (success), R_vis, failures, coverage and the SVDD candidates, as Markdown."""
    tasks = list(results["tasks"])
    methods = results["config"]["methods"]
    head = "| Method | " + " | ".join(TASK_LABELS[t] for t in tasks) + " |\n"
    rule = "|---|" + "---|" * len(tasks) + "\n"
    lines = ["### Success (Table I)\n", head, rule]
    lines += _success_rows(results, "successes", "ratio_to_second_best", bold=True)
    lines += [
        "\n### Success with the object inside the image (the paper's wording, occlusion ignored)\n",
        head,
        rule,
        *_success_rows(results, "successes_in_image", "ratio_to_second_best_in_image"),
        "\n### Success with at least one object point visible at every step (the paper's \"the object "
        'remains visible throughout", occlusion counted)\n',
        head,
        rule,
        *_success_rows(results, "successes_object_seen", "ratio_to_second_best_object_seen"),
    ]
    lines += [
        "\n### Object placed, visibility aside (and the share of steps with the object in view)\n",
        head,
        rule,
    ]
    for m in methods:
        cells = []
        for t in tasks:
            s = results["tasks"][t]["methods"][m]
            share = s.get("steps_in_view_share")
            cells.append(
                f"{s.get('task_achieved', 0)}/{s['episodes']} ({'n/a' if share is None else f'{share:.0%}'})"
            )
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    lines += ["\n### Mean R_vis per episode (± 1 standard error)\n", head, rule]
    for m in methods:
        per_task = [results["tasks"][t]["methods"][m] for t in tasks]
        cells = [f"{s['r_vis_mean']:.3f} ± {s['r_vis_se']:.3f}" for s in per_task]
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    lines += paired_table(results)
    lines += [
        "\n### Failure breakdown (all tasks; section V-D)\n",
        "| Method | episodes | success | in the image | one point seen | "
        + " | ".join(FAILURE_LABELS[c] for c in FAILURE_CATEGORIES)
        + " |\n",
        "|---|---|---|---|---|" + "---|" * len(FAILURE_CATEGORIES) + "\n",
    ]
    for m in methods:
        o = results["overall"][m]
        other = [o.get(k) for k in ("successes_in_image", "successes_object_seen")]
        lines.append(
            f"| {METHOD_LABELS[m]} | {o['episodes']} | {o['successes']} | "
            + " | ".join("n/a" if n is None else str(n) for n in other)
            + " | "
            + " | ".join(str(o["failures"][c]) for c in FAILURE_CATEGORIES)
            + " |\n"
        )
    lines += [
        "\n### Coverage of fixed views (section V-A)\n",
        "| Task | views | best fixed view C_v | per-step best view C | views visible throughout | "
        "best view changes |\n",
        "|---|---|---|---|---|---|\n",
    ]
    for t in tasks:
        c = results["tasks"][t]["coverage"]
        lines.append(
            f"| {TASK_LABELS[t]} | {c['n_views']} ({c['views']}) | {c['best_fixed_view_coverage']:.2f} | "
            f"{c['per_step_best_coverage']:.2f} | {c['views_full_throughout']} | "
            f"{c['per_step_best_view_changes']} |\n"
        )
    lines += sight_table(results)
    if "egoavflow" in methods:
        lines += [
            "\n### Logged SVDD candidates and plans\n",
            "| Task | replans | predicted R_vis of the chosen plan | realised R_vis | "
            "candidate reward spread | flow error (m) EgoAVFlow / HVI | "
            "camera IK unreachable EgoAVFlow / HVI |\n",
            "|---|---|---|---|---|---|---|\n",
        ]
        for t in tasks:
            ms = results["tasks"][t]["methods"]
            e = ms["egoavflow"]
            h = ms.get("hvi", {})
            sv = e.get("svdd", {})
            lines.append(
                f"| {TASK_LABELS[t]} | {e['replans']} | {_f(sv.get('predicted_r_vis'))} | "
                f"{_f(e['realised_r_vis_per_replan'])} | {_f(sv.get('candidate_reward_spread'))} | "
                f"{_f(e['flow_error_m'])} / {_f(h.get('flow_error_m'))} | "
                f"{_f(e['camera_unreachable_share'])} / {_f(h.get('camera_unreachable_share'))} |\n"
            )
    lines += [
        "\n### pi_r and f on their own training demonstrations (metres; the env grasps within 2 cm)\n",
        "| Task | samples | chunk error | first step | grasp moment (median) | grasps within 2 cm | "
        "baseline: mean position | baseline: hold the pose | f's future flow | baseline: points held |\n",
        "|---|---|---|---|---|---|---|---|---|---|\n",
    ]
    for t in tasks:
        f = results["tasks"][t].get("fit")
        if f:
            lines.append(
                f"| {TASK_LABELS[t]} | {f['samples']} | {_f(f['chunk_error_m'])} | "
                f"{_f(f['first_step_error_m'])} | "
                f"{_f(f['grasp_error_median_m'])} | {_f(f['grasp_within_2cm'])} | "
                f"{_f(f['mean_position_baseline_m'])} | {_f(f['hold_pose_baseline_m'])} | "
                f"{_f(f.get('flow_error_m'))} | {_f(f.get('flow_hold_baseline_m'))} |\n"
            )
    return "".join(lines)


def _success_rows(results: dict, key: str, ratio_key: str, bold: bool = False) -> list[str]:
    """One row per method of a success table (successes by the criterion ``key``, "n/a" where the
    records predate it), then EgoAVFlow's ratio to the second best by the same criterion."""
    tasks, methods = list(results["tasks"]), results["config"]["methods"]
    lines = []
    for m in [m for m in TABLE_ORDER if m in methods]:
        cells = []
        for t in tasks:
            s = results["tasks"][t]["methods"][m]
            n = s.get(key)
            cell = "n/a" if n is None else f"{n}/{s['episodes']}"
            cells.append(f"**{cell}**" if bold and m == "egoavflow" else cell)
        label = f"**{METHOD_LABELS[m]}**" if bold and m == "egoavflow" else METHOD_LABELS[m]
        lines.append(f"| {label} | " + " | ".join(cells) + " |\n")
    if "egoavflow" in methods and len(methods) > 1:
        ratios = [_fmt_ratio(results["tasks"][t].get(ratio_key)) for t in tasks]
        lines.append("| ratio to second best | " + " | ".join(f"({r})" for r in ratios) + " |\n")
    return lines


def _pct_interval(ci: list | tuple | None) -> str:
    return "n/a" if ci is None else f"{100 * ci[0]:.0f}-{100 * ci[1]:.0f} %"


def _p(p: float | None) -> str:
    return "n/a" if p is None else f"{p:.3f}" if p >= 0.001 else "<0.001"


def _discordant(c: dict | None) -> str:
    return "n/a" if c is None else f"{c['a_only']} / {c['b_only']} (p {_p(c['p_value'])})"


def _paired_rows(rows: list[tuple[str, str, dict]]) -> list[str]:
    """One Markdown row per (task, what is compared against, :func:`compare_methods`'s result)."""
    lines = [
        "| Task | against | pairs | success | success in the image | success, one point seen | placed "
        "| grasp failure | R_vis difference |\n",
        "|---|---|---|---|---|---|---|---|---|\n",
    ]
    for task, against, c in rows:
        d = c["r_vis"]
        diff = "n/a" if d["mean"] is None else f"{d['mean']:+.3f} ± {d['se']:.3f} (p {_p(d['p_value'])})"
        outcomes = ("success", "success_in_image", "success_object_seen", "placed", "grasp_failure")
        cells = [_discordant(c.get(k)) for k in outcomes]
        lines.append(f"| {task} | {against} | {c['pairs']} | " + " | ".join(cells) + f" | {diff} |\n")
    return lines


def paired_table(results: dict) -> list[str]:
    """EgoAVFlow against each other method on the same seeds, per task and pooled over tasks (and a
    variant against the folder's own evaluation); then every method's success rates with 95 %
    Wilson intervals."""
    per_task = [(TASK_LABELS[t], results["tasks"][t].get("paired") or {}) for t in results["tasks"]]
    if len(results["tasks"]) > 1:
        per_task.append(("All tasks", results.get("paired_overall") or {}))
    rows = [(task, METHOD_LABELS[m], c) for task, paired in per_task for m, c in paired.items()]
    lines = []
    if rows:
        lines += [
            "\n### EgoAVFlow against each method on the same seeds (paired, two-sided)\n",
            "Per outcome, the seeds on which only EgoAVFlow / only the other method had it (McNemar's "
            "exact test on those seeds), and the mean over seeds of EgoAVFlow's R_vis minus the other's "
            "(± 1 SE; Wilcoxon signed-rank).\n\n",
            *_paired_rows(rows),
        ]
    main = [
        (TASK_LABELS[t], f"{METHOD_LABELS[m]}, own evaluation", c)
        for t in results["tasks"]
        for m, c in (results["tasks"][t].get("paired_with_main") or {}).items()
    ]
    if main:
        lines += [
            f"\n### Variant `{results.get('variant')}` against the folder's own evaluation (same policy, "
            "same seeds, paired)\n",
            "Per outcome, the seeds on which only the variant / only the folder's evaluation had it, "
            "and the variant's R_vis minus the evaluation's.\n\n",
            *_paired_rows(main),
        ]
    if not lines:
        return []
    head = "| Method | " + " | ".join(TASK_LABELS[t] for t in results["tasks"]) + " |\n"
    lines += [
        "\n### Success rates with 95 % Wilson intervals (strict; in the image; one point seen)\n",
        head,
        "|---|" + "---|" * len(results["tasks"]) + "\n",
    ]
    for m in results["config"]["methods"]:
        keys = ("success_ci95", "success_in_image_ci95", "success_object_seen_ci95")
        cells = [
            "; ".join(_pct_interval(s.get(k)) for k in keys)
            for s in (results["tasks"][t]["methods"][m] for t in results["tasks"])
        ]
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    return lines


SIGHT_LABELS = {
    "visible": "visible",
    "outside_image": "outside the image",
    "widowx": "behind the WidowX",
    "z1": "behind the Z1",
    "scene": "behind the scene (shelf, table, fixtures)",
    "object": "behind the object itself",
}


def sight_table(results: dict) -> list[str]:
    """Where the object's query points were over every step of every episode: what an out-of-view
    failure comes from."""
    rows = [
        (t, m, results["tasks"][t]["methods"][m].get("sight_shares"))
        for t in results["tasks"]
        for m in results["config"]["methods"]
    ]
    logged = [r for r in rows if r[2]]
    if not logged:
        return []
    categories = list(logged[0][2])
    lines = [
        "\n### Where the object's query points were (share of point-steps over all episodes)\n",
        "| Task | Method | " + " | ".join(SIGHT_LABELS.get(c, c) for c in categories) + " |\n",
        "|---|---|" + "---|" * len(categories) + "\n",
    ]
    for t, m, shares in rows:
        cells = [f"{shares[c]:.0%}" for c in categories] if shares else ["n/a"] * len(categories)
        lines.append(f"| {TASK_LABELS[t]} | {METHOD_LABELS[m]} | " + " | ".join(cells) + " |\n")
    return lines


def timing_table(results: dict) -> str:
    """Wall time of each stage per task (this run's, summed over resumes where a stage was redone)."""
    methods = results["config"]["methods"]
    baselines = [m for m in methods if m in BASELINE_METHODS]
    lines = [
        "\n### Wall time per stage (minutes)\n",
        "| Task | demos | conversion | training | "
        + "".join(f"{METHOD_LABELS[m]}: data + training | " for m in baselines)
        + " | ".join(f"eval {METHOD_LABELS[m]}" for m in methods)
        + " |\n",
        "|---|---|---|---|" + "---|" * (len(baselines) + len(methods)) + "\n",
    ]
    for t, task in results["tasks"].items():
        stages = task["stages"]
        cells = [_minutes(stages.get(k, {}).get("wall_s")) for k in ("demos", "dataset", "train")]
        for m in baselines:
            # The image baseline's share includes the conversion with video.
            keys = [f"dataset_{m}", f"train_{m}"] + (["dataset_images"] if m == "image_diffusion" else [])
            times = [stages[k]["wall_s"] for k in keys if "wall_s" in stages.get(k, {})]
            cells.append(_minutes(sum(times) if times else None))
        cells += [_minutes(task["methods"][m].get("wall_s")) for m in methods]
        lines.append(f"| {TASK_LABELS[t]} | " + " | ".join(cells) + " |\n")
    return "".join(lines)


def _minutes(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{seconds / 60:.1f}"


def _f(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def plot_r_vis(results: dict, path: Path) -> None:
    """The reward figure: mean R_vis per task and method, error bars 1 standard error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, methods = list(results["tasks"]), results["config"]["methods"]
    colours = METHOD_COLOURS
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(tasks), 3.4), constrained_layout=True)
    for i, m in enumerate(methods):
        mean = [results["tasks"][t]["methods"][m]["r_vis_mean"] for t in tasks]
        se = [results["tasks"][t]["methods"][m]["r_vis_se"] for t in tasks]
        x = np.arange(len(tasks)) + (i - (len(methods) - 1) / 2) * width
        ax.bar(
            x,
            mean,
            width,
            yerr=se,
            capsize=3,
            color=colours[m],
            edgecolor="k",
            lw=0.5,
            label=METHOD_LABELS[m],
        )
    ax.set_xticks(np.arange(len(tasks)))
    ax.set_xticklabels([TASK_LABELS[t] for t in tasks])
    # R_vis is at most 1: the band above it holds the legend in one row, clear of every bar.
    ax.set_ylim(0, 1.15)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("mean R_vis per episode")
    n = results["config"]["n_episodes"]
    ax.set_title(f"Visibility reward ({n} episodes per task and method; error bars: 1 SE)", fontsize=9)
    ax.legend(fontsize=8, loc="upper center", ncols=len(methods), frameon=False)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_failures(results: dict, path: Path) -> None:
    """Section V-D's figure: per failure category, each method's share of those failures (with counts)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = results["config"]["methods"]
    colours = METHOD_COLOURS
    fig, ax = plt.subplots(figsize=(6.5, 3.2), constrained_layout=True)
    y = np.arange(len(FAILURE_CATEGORIES))
    left = np.zeros(len(FAILURE_CATEGORIES))
    totals = np.array(
        [sum(results["overall"][m]["failures"][c] for m in methods) for c in FAILURE_CATEGORIES]
    )
    for m in methods:
        counts = np.array([results["overall"][m]["failures"][c] for c in FAILURE_CATEGORIES], dtype=float)
        share = np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)
        ax.barh(y, share, left=left, color=colours[m], edgecolor="k", lw=0.5, label=METHOD_LABELS[m])
        for yi, (s, c, lft) in enumerate(zip(share, counts, left, strict=True)):
            if c > 0:
                ax.text(lft + s / 2, yi, str(int(c)), ha="center", va="center", fontsize=8)
        left += share
    ax.set_yticks(y)
    ax.set_yticklabels(
        [f"{FAILURE_LABELS[c]} ({int(n)})" for c, n in zip(FAILURE_CATEGORIES, totals, strict=True)]
    )
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of the category's failures (numbers: episodes)")
    ax.set_title("Failure breakdown over all tasks (categories in chronological order)", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _threads_line(results: dict) -> str:
    """Which torch thread counts the evaluation ran with (they decide the sampled plans in detail)."""
    summaries = [s for task in results["tasks"].values() for s in task["methods"].values()]
    counts = sorted({n for s in summaries for n in s.get("torch_threads", [])})
    if not counts:
        return "Evaluation torch threads: not logged (records written before they were).\n\n"
    unlogged = sum(not s.get("torch_threads") for s in summaries)
    note = f" ({unlogged} task-method evaluations written before it was logged)" if unlogged else ""
    return f"Evaluation torch threads: {', '.join(map(str, counts))}{note}.\n\n"


def variant_line(config: dict) -> str:
    """What an evaluation variant changes, in words ("" for the benchmark itself)."""
    parts = []
    if config.get("n_action_steps") is not None:
        parts.append(f"H = {config['n_action_steps']} executed steps per plan, not the trained policy's own")
    if config.get("oracle_tracking"):
        parts.append(
            "perfect tracking: the policy's flow observation holds every query point at its true "
            "position, flagged seen (the env still scores what the camera sees)"
        )
    if config.get("perception") == "live":
        parts.append(
            "live perception: the policy's flow comes from the live tracker on the rendered colour and "
            "depth (`--env.perception=live`), not the simulator's truth"
        )
    if not parts:
        return ""
    return "Evaluation variant of the trained policies: " + "; ".join(parts) + ".\n\n"


def write_outputs(out: Path, results: dict) -> None:
    """``results.json``, ``results.md``, ``r_vis.png`` and ``failures.png`` in ``out`` (the results
    folder, or a variant's ``variants/<name>``)."""
    out.mkdir(parents=True, exist_ok=True)
    plot_r_vis(results, out / "r_vis.png")
    plot_failures(results, out / "failures.png")
    cfg = results["config"]
    variant = results.get("variant")
    to_root = "../../" if variant else ""  # the task folders are in the results folder
    title = f"# EgoAVFlow simulation benchmark{' (--quick)' if cfg['quick'] else ''}"
    md = [
        title + (f", evaluation variant `{variant}`" if variant else "") + "\n\n",
        f"Regenerate: `{results['command']}`\n\n",
        variant_line(cfg),
        f"Episodes per task and method: {cfg['n_episodes']} (seeds {EVAL_SEED_BASE}.."
        f"{EVAL_SEED_BASE + cfg['n_episodes'] - 1}, the same for every method); policy `{cfg['preset']}` "
        f"preset, {cfg['train_steps']} training steps on {cfg['n_demos']} simulated human demonstrations "
        f"per task; this invocation took {results['wall_s'] / 60:.1f} min (a resumed or aggregating "
        "run counts only its own part; the stages' times are in the last table).\n\n",
        _threads_line(results),
        markdown_tables(results),
        timing_table(results),
        "\n![R_vis](r_vis.png)\n\n![failures](failures.png)\n\n",
        *[f"![coverage {t}]({to_root}{t}/coverage.png)\n\n" for t in results["tasks"]],
    ]
    (out / "results.md").write_text("".join(md))
    write_json(out / "results.json", results)
