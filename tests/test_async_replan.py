"""Background replanning (``policies/egoavflow/async_replan.py``): which plan's which step each tick
executes, against the schedule worked out by hand; late plans; the episode reset; held depth frames;
and the tiny trained policy through it."""

from __future__ import annotations

import logging
import os
import sys
import threading
from collections import deque
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lerobot_egoavflow.policies.egoavflow.async_replan import BackgroundReplanner

from lerobot_egoavflow.features import ACTION, CAMERA_POSE, DEPTH, FLOW, STATE

H, T = 4, 10  # n_action_steps, horizon


class FakePolicy:
    """Plans whose step j of the plan made at tick s is the action ``[s, j]``; the tick is read from
    the history's last state (the observation of tick s holds s), so a wrong history shows."""

    def __init__(self, gate: threading.Event | None = None):
        self.config = SimpleNamespace(n_obs_steps=2, horizon=T, n_action_steps=H)
        self.gate = gate
        self.histories: list[torch.Tensor] = []
        self.fused: list[float] = []
        self.last_plan = None
        self.reset()

    def reset(self) -> None:
        self._queues = {k: deque(maxlen=2) for k in (STATE, FLOW, CAMERA_POSE)}
        self._queues[ACTION] = deque(maxlen=H)

    def predict_action_chunk(self, history, generator=None):
        if self.gate is not None:
            assert self.gate.wait(10.0), "the test never released the plan"
        self.histories.append(history[STATE][0, :, 0].clone())
        s = float(history[STATE][0, -1, 0])
        self.last_plan = SimpleNamespace(tick=s)
        return torch.stack([torch.tensor([s, float(j)]) for j in range(T)])[None]

    def _observe_depth(self, batch):
        self.fused.append(float(batch[DEPTH].reshape(-1)[0]))


def observation(t: int, depth: bool = False) -> dict[str, torch.Tensor]:
    obs = {STATE: torch.full((1, 10), float(t)), FLOW: torch.zeros(1, 5, 4), CAMERA_POSE: torch.zeros(1, 9)}
    if depth:
        obs[DEPTH] = torch.full((1, 1, 2, 2), float(t))
    return obs


def run(replanner: BackgroundReplanner, ticks: range) -> list[tuple[int, int]]:
    return [tuple(int(v) for v in replanner.select_action(observation(t), None)[0]) for t in ticks]


@pytest.mark.parametrize("lead", [0, 2, T - H - 1])
def test_on_time_plans_execute_h_steps_each_at_their_own_ticks(lead):
    """Plans in line (threaded=False), so always on time: the plan from tick s is started when `lead`
    steps are left, swapped in at the H boundary, and tick t executes its step t - s."""
    policy = FakePolicy()
    replanner = BackgroundReplanner(policy, lead, threaded=False)
    executed = run(replanner, range(3 * H))
    # By hand: plan 0 from tick 0 covers ticks 0..H-1; plan n (n >= 1) is made at tick n*H - lead - 1
    # (with a lead of H or more: at the tick its predecessor came in) and covers ticks n*H .. n*H + H - 1.
    starts = [0] + [max(n * H - lead - 1, (n - 1) * H) for n in (1, 2)]
    assert executed == [(starts[t // H], t - starts[t // H]) for t in range(3 * H)]
    assert [h["swapped_tick"] for h in replanner.history] == [0, H, 2 * H]
    assert all(h["late_ticks"] == 0 for h in replanner.history)
    # Each plan saw the two observations up to its own tick (the history is repeated at the start).
    assert [h.tolist() for h in policy.histories[:3]] == [[max(s - 1, 0), s] for s in starts]
    assert replanner.plan.tick == starts[2]  # the plan swapped in last (last_plan: the latest made)


def test_a_late_plan_lets_the_last_plan_continue_then_comes_in_at_its_step(caplog):
    gate = threading.Event()
    policy = FakePolicy(gate)
    gate.set()  # the first plan (in line) passes
    replanner = BackgroundReplanner(policy, 1, threaded=True)
    caplog.set_level(logging.WARNING)
    assert run(replanner, range(2)) == [(0, 0), (0, 1)]
    gate.clear()  # the plan started at tick 2 (1 step left after it) is held back
    assert run(replanner, range(2, 6)) == [(0, 2), (0, 3), (0, 4), (0, 5)]  # ticks 4, 5: overrun
    assert replanner.overrun_ticks == 2 and "not ready at tick 4" in caplog.text
    gate.set()
    replanner.job.wait()
    # Tick 6 takes the late plan at its step 6 - 2 = 4; it was due at tick 4: 2 ticks late.
    assert run(replanner, range(6, 8)) == [(2, 4), (2, 5)]
    assert replanner.history[-1]["late_ticks"] == 2 and replanner.history[-1]["waited"] == 0
    assert "2 tick(s) late" in caplog.text


def test_a_tick_waits_only_when_the_last_plans_horizon_is_spent(caplog):
    gate = threading.Event()
    gate.set()
    policy = FakePolicy(gate)
    replanner = BackgroundReplanner(policy, 0, threaded=True)
    caplog.set_level(logging.WARNING)
    run(replanner, range(H - 1))
    gate.clear()  # the plan started at tick H - 1 is held until the tick after the last plan's T steps
    assert run(replanner, range(H - 1, T)) == [(0, t) for t in range(H - 1, T)]
    threading.Timer(0.2, gate.set).start()
    assert run(replanner, range(T, T + 1)) == [(H - 1, T - H + 1)]  # waited, then its step for tick T
    assert replanner.history[-1]["waited"] == 1 and replanner.blocked_s > 0.1
    assert "this tick waits for it" in caplog.text


def test_reset_waits_for_the_plan_in_flight_and_drops_it():
    gate = threading.Event()
    gate.set()
    policy = FakePolicy(gate)
    replanner = BackgroundReplanner(policy, 2, threaded=True)
    run(replanner, range(1))
    gate.clear()
    run(replanner, range(1, 2))  # starts the plan from tick 1 (2 steps left), held back
    job = replanner.job
    assert job is not None and not job.done()
    threading.Timer(0.2, gate.set).start()
    policy.reset()
    replanner.reset()
    assert job.done() and replanner.job is None and replanner.chunk is None
    # The new episode starts with a plan of its own first observation (ticks count from 0 again).
    assert run(replanner, range(100, 102)) == [(100, 0), (100, 1)]


def test_depth_frames_wait_for_the_plan_in_flight():
    gate = threading.Event()
    gate.set()
    policy = FakePolicy(gate)
    replanner = BackgroundReplanner(policy, 2, threaded=True)
    replanner.select_action(observation(0, depth=True), None)
    gate.clear()
    replanner.select_action(observation(1), None)  # starts the plan from tick 1, held back
    replanner.select_action(observation(2, depth=True), None)  # held: a plan is reading the scene
    assert policy.fused == [0.0]
    gate.set()
    replanner.job.wait()
    replanner.select_action(observation(3, depth=True), None)
    assert policy.fused == [0.0, 2.0, 3.0]  # the held frame first, in order


def test_the_tiny_policy_executes_its_plans_steps_for_each_tick():
    """The trained fixture policy with replan_lead_steps: each tick's action is the step for that tick
    of the plan made from the observation history of the tick it started at; a second run from the same
    seed repeats the actions."""
    from checkpoint_fixture import load, observations

    policy, pre, _ = load()
    policy.config.view_sampling = "prior"
    plans: list[tuple[torch.Tensor, torch.Tensor]] = []
    predict = policy.predict_action_chunk

    def recording(history, generator=None):
        out = predict(history, generator=generator)
        plans.append((history[STATE].clone(), out.clone()))
        return out

    policy.predict_action_chunk = recording
    h, t_max = policy.config.n_action_steps, policy.config.horizon
    lead = t_max - h - 1
    obs = [pre(o) for o in observations(3 * h, batch_size=1)]

    def rollout() -> list[torch.Tensor]:
        policy.config.replan_lead_steps = lead
        policy.replanner = BackgroundReplanner(policy, lead, threaded=False)
        policy.reset()
        torch.manual_seed(5)
        with torch.inference_mode():  # as LeRobot's inference engine calls it
            return [policy.select_action(dict(o)) for o in obs]

    actions = rollout()
    starts = [0] + [n * h - lead - 1 for n in (1, 2)]
    assert len(plans) == 4  # the fourth, started at tick 3h - lead - 1, would come in at tick 3h
    for t, action in enumerate(actions):
        n = t // h
        history, chunk = plans[n]
        np.testing.assert_array_equal(history[0, -1].numpy(), obs[starts[n]][STATE][0].numpy())
        torch.testing.assert_close(action, chunk[:, t - starts[n]])
    plans.clear()
    again = rollout()
    for a, b in zip(actions, again, strict=True):
        torch.testing.assert_close(a, b)


def test_the_lead_must_leave_room_for_a_late_plan():
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

    EgoAVFlowConfig(preset="small", replan_lead_steps=11)
    with pytest.raises(ValueError, match=r"replan_lead_steps must be None or in \[0, .* = 11\]"):
        EgoAVFlowConfig(preset="small", replan_lead_steps=12)


def test_lerobots_inference_engine_runs_and_resets_the_background_plans():
    """LeRobot's sync inference engine (what lerobot-rollout drives) over two episodes: with plans in
    line (threaded=False) the second episode's actions after the engine's reset equal a fresh policy's
    on the same observations and seed; with the thread, every tick gets a finite action, each
    episode's plans count from its own first tick, and a plan from the thread comes in."""
    from checkpoint_fixture import load, observations
    from lerobot.rollout.inference.sync import SyncInferenceEngine

    def engine_for(threaded: bool):
        policy, pre, post = load()
        policy.config.view_sampling = "prior"
        lead = policy.config.horizon - policy.config.n_action_steps - 1
        policy.config.replan_lead_steps = lead
        if not threaded:
            policy.replanner = BackgroundReplanner(policy, lead, threaded=False)
        names = [f"a{i}" for i in range(19)]
        engine = SyncInferenceEngine(policy, pre, post, {ACTION: {"names": names}}, names, "", "cpu", "")
        return policy, engine

    frames = [{k: v[0].numpy() for k, v in o.items()} for o in observations(14, batch_size=1)]

    def episode(engine, part) -> list[torch.Tensor]:
        engine.reset()
        torch.manual_seed(7)
        return [engine.get_action(dict(f)) for f in part]

    _, engine = engine_for(threaded=False)
    episode(engine, frames[:7])
    second = episode(engine, frames[3:])
    _, fresh = engine_for(threaded=False)
    for a, b in zip(second, episode(fresh, frames[3:]), strict=True):
        torch.testing.assert_close(a, b)

    policy, engine = engine_for(threaded=True)
    for part in (frames[:7], frames[3:]):
        actions = episode(engine, part)
        assert all(a.shape == (19,) and torch.isfinite(a).all() for a in actions)
        assert policy.replanner.history[0]["started_tick"] == 0
        if policy.replanner.job is not None:  # a plan in flight comes in on the next tick once done
            policy.replanner.job.wait()
            engine.get_action(dict(part[-1]))
        assert len(policy.replanner.history) >= 2  # the first plan and one from the thread
    assert torch.get_num_threads() == 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_the_plan_thread_can_run_nicer_than_the_control_thread():
    seen: list[int] = []

    class NicenessPolicy(FakePolicy):
        def predict_action_chunk(self, history, generator=None):
            seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
            return super().predict_action_chunk(history, generator)

    policy = NicenessPolicy()
    replanner = BackgroundReplanner(policy, 2, threaded=True, nice=5)
    run(replanner, range(2))
    replanner.job.wait()
    control = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert seen == [control, min(19, control + 5)]  # the first plan in line, the next in the thread
